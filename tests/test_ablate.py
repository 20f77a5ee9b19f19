"""`edgevr ablate` runs every row of the paper's Table 2 and the baselines it tried, on one model."""

import json

from test_eval import INTENTIONS, SMALL, cli, records  # noqa: F401  (cli is a fixture)

from edgevr.report import ROWS


def test_ablate_runs_every_row_on_one_model(cli, tmp_path):
    out = tmp_path / "abl"
    assert cli(["ablate"] + INTENTIONS[1:] + SMALL + ["--limit", "2", "--out", str(out)]) == 0
    table = json.loads((out / "ablation.json").read_text())
    assert table["task"] == "intentions" and [r["row"] for r in table["rows"]] == [r.key for r in ROWS]
    for row, got in zip(ROWS, table["rows"]):
        s = json.loads((out / row.key / "summary.json").read_text())
        assert (s["mode"], s["order"], s["ablation"]) == (row.mode, row.order, row.ablation) and s["n"] == 2
        assert got["summary"]["accuracy"] == s["accuracy"]
        # the plain rows run one pass; every loop row runs the second pass
        assert all(r["skipped_pass2"] == (row.mode == "baseline") for r in records(out / row.key))
    md = (out / "ablation.md").read_text()
    assert all(f"| {r.name} |" in md for r in ROWS)


def test_the_no_mlp_row_needs_a_reasoner_trained_without_it(cli, tmp_path, capsys):
    argv = ["ablate"] + INTENTIONS[1:] + ["--reasoner", str(tmp_path / "trained"), "--out", str(tmp_path / "a")]
    assert cli(argv) == 2
    assert "--no-mlp-reasoner" in capsys.readouterr().err
    assert cli(argv + ["--rows", "plain-image_first,bogus"]) == 2
    assert "unknown row(s) bogus" in capsys.readouterr().err
