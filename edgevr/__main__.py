from edgevr.cli import main

raise SystemExit(main())
