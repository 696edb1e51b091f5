"""Offline tools around the node: bag conversion and reading (`bag/`), replay of a bag directly or
through the node, the demo, the speed benchmarks, and the harness that starts the node as a
subprocess (`node_client`, also used by the tests)."""
