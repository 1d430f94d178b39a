"""vdse stage tire_force_rls: the pure core in core.py, the Zenoh process wrapper in service.py."""
