"""hilo's scene features (`hilo.features.v1`) re-implemented in numpy, for the TraCI baseline.

This package exists only for `scripts/baseline_traci.py`: the "alternative a user would write"
instead of hilo (a Python loop over TraCI calling the same ONNX model). hilo itself never uses it;
its one featurizer is the daemon's (`daemon/src/scene/featurizer.rs`). `scripts/test_baseline.py`
checks that this port reproduces the daemon's recorded features.

Modules:
    schema    the constants of `daemon/src/schema.rs`
    roadmap   the session map of `daemon/src/scene/map.rs` (+ `bridge/src/map.rs`), from TraCI
    features  session state (history rings, lane matching), paths, the featurizer, the commands
    sim       the TraCI side of `bridge/src/{sumo,scene,control}.rs`
"""
