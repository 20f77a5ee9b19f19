# frames from a folder -> edgevr -> answers as JSONL.
#   python examples/dora/make_frames.py            # a few synthetic frames in examples/dora/frames/
#   dora run examples/dora/dataflow.yml --stop-after 120
# Pin the transport to loopback (no multicast): DORA_ZENOH_CONFIG_OVERLAY=examples/dora/zenoh-loopback.json5
nodes:
  - id: frames
    path: frames_from_folder.py
    inputs:
      tick: dora/timer/millis/500
    outputs:
      - image

  - id: edgevr
    path: python
    args: -m edgevr.dora --model tiny-qwen2.5-vl --mode loop --max-new-tokens 16 --question "Who wants help?"
    inputs:
      image:
        source: frames/image
        queue_size: 1
    outputs:
      - text

  - id: sink
    path: jsonl_sink.py
    inputs:
      text: edgevr/text
    env:
      OUT: answers.jsonl
