"""vdse stage mu_sp (pure core in core.py, Zenoh wrapper in service.py)."""
