"""vdse stage state_ckf (pure core in core.py, Zenoh wrapper in service.py)."""
