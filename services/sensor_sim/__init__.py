"""Sensor simulator: a vehicle plant richer than the estimator's 7-DOF model, the paper's scenarios,
production-grade sensors and ground truth. Public API in :mod:`services.sensor_sim.core`
(``load_scenario``, ``list_scenarios``, ``simulate``). No Zenoh here: the service wraps this core."""
