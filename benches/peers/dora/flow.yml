# The peer measured beside cel's transport (docs/benchmarks.md, "A peer: dora-rs"): the same
# five-hop shape as `cel-bench-loop`'s stand-in loop, on dora-rs 1.1.0 with Python nodes.
# A source captures a 480x480 RGB frame (691,200 bytes, every byte written) at 30 Hz, four
# relays pass small messages on (perception -> memory -> cognition -> policy) and the policy's
# action goes back to the source. Nothing is computed: this is the middleware alone.
#   benches/peers/dora/run.sh [FRAMES]
nodes:
  - id: simulator
    path: source.py
    inputs:
      tick: dora/timer/millis/33
      action: policy/out
    outputs:
      - frame
  - id: perception
    path: relay.py
    inputs:
      in: simulator/frame
    outputs:
      - out
  - id: memory
    path: relay.py
    inputs:
      in: perception/out
    outputs:
      - out
  - id: cognition
    path: relay.py
    inputs:
      in: memory/out
    outputs:
      - out
  - id: policy
    path: relay.py
    inputs:
      in: cognition/out
    outputs:
      - out
