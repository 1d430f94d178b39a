"""vdse stage tire_force_rls (pure core in core.py, Zenoh wrapper in service.py)."""
