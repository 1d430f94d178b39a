"""vdse stage state_ckf: the pure core in core.py, the Zenoh process wrapper in service.py."""
