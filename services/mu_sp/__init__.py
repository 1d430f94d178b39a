"""vdse stage mu_sp: the pure core in core.py, the Zenoh process wrapper in service.py."""
