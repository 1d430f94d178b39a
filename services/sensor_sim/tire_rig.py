"""A flat-track tire rig for the simulated cars: steady-state pure-slip samples of a car's PLANT tire.

This is how a user would get the data for ``vdse fit-tire``: the tire runs at a fixed load on a surface of
friction factor mu = 1, swept in slip ratio at zero slip angle and in slip angle at zero slip ratio; the
rig records (F_z, slip, alpha, F_x, F_y) in steady state (no relaxation, no wheel dynamics), optionally
with force noise. The plant tire (:class:`services.sensor_sim.tire.PlantTire`) is not the estimator's
model family (its own load sensitivity of D_x, MF-Tyre combined slip), so the fit is not exact.

Output CSV: a header comment ``# alpha_convention = vdse`` (or ``iso``), comment lines naming the car and
the sweep, then columns ``fz, slip, alpha, fx, fy`` (SI). ``vdse`` convention: alpha as in Eq. 7 of the
paper, F_y opposite to alpha; ``iso``: alpha = delta - atan(v_y/v_x), F_y with the sign of alpha.

Command line (also writes the car's data sheet as a vehicle file, the start of its estimator file)::

    python -m services.sensor_sim.tire_rig --car suv --out suv_tire.csv [--datasheet suv_datasheet.toml]
        [--loads 2500,3750,5000,6250,7500] [--noise 20 --seed 1] [--alpha-convention vdse|iso]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from services.common.params import ConfigError, VehicleParams

from .cars import Car, load_car
from .tire import PlantTire

COLUMNS = ("fz", "slip", "alpha", "fx", "fy")
CONVENTIONS = ("vdse", "iso")


def default_loads(car: Car) -> tuple[float, ...]:
    """Five loads: 0.5, 0.75, 1, 1.25 and 1.5 x the car's mean static wheel load, rounded to 10 N."""
    w = car.vehicle.mass * 9.81 / 4.0
    return tuple(float(round(f * w, -1)) for f in (0.5, 0.75, 1.0, 1.25, 1.5))


def pure_slip_samples(car, loads=None, slip_max: float = 1.0, n_slip: int = 81, alpha_max: float = 0.35,
                      n_alpha: int = 57, noise: float = 0.0, seed: int = 0,
                      alpha_convention: str = "vdse") -> dict[str, np.ndarray]:
    """Steady-state pure-slip samples of a car's plant tire on mu = 1.

    Parameters
    ----------
    car : str, Path or Car
        Shipped car name, car file or :class:`~services.sensor_sim.cars.Car`.
    loads : sequence of float, optional
        Wheel loads [N] (default :func:`default_loads`).
    slip_max, n_slip : float, int
        Slip-ratio sweep: ``n_slip`` points in [-slip_max, slip_max] without 0.
    alpha_max, n_alpha : float, int
        Slip-angle sweep [rad]: ``n_alpha`` points in [-alpha_max, alpha_max] without 0.
    noise : float
        Standard deviation of the force noise [N] (0: exact).
    seed : int
        Seed of the noise.
    alpha_convention : {"vdse", "iso"}
        Sign convention of the slip angle in the output.

    Returns
    -------
    dict[str, np.ndarray]
        Columns ``fz, slip, alpha, fx, fy``.
    """
    c = load_car(car)
    if alpha_convention not in CONVENTIONS:
        raise ConfigError(f"alpha_convention must be one of {', '.join(CONVENTIONS)}, got {alpha_convention!r}")
    if not (0.0 < slip_max <= 1.0 and 0.0 < alpha_max < 1.5 and n_slip >= 3 and n_alpha >= 3 and noise >= 0):
        raise ConfigError("tire rig: need 0 < slip_max <= 1, 0 < alpha_max < 1.5 rad, >= 3 points per sweep, noise >= 0")
    loads = default_loads(c) if loads is None else tuple(float(f) for f in loads)
    if not loads or any(not (f > 0) for f in loads):
        raise ConfigError(f"tire rig: loads must be > 0 N, got {loads}")
    tire = PlantTire(c.tire, c.plant_tire)
    s = np.linspace(-slip_max, slip_max, n_slip)
    s = s[s != 0.0]
    a = np.linspace(-alpha_max, alpha_max, n_alpha)
    a = a[a != 0.0]
    rows = []
    for fz in loads:
        fx, _ = tire.forces(s, np.zeros_like(s), fz, 1.0)
        rows.append(np.column_stack([np.full_like(s, fz), s, np.zeros_like(s), fx, np.zeros_like(s)]))
        _, fy = tire.forces(np.zeros_like(a), a, fz, 1.0)
        rows.append(np.column_stack([np.full_like(a, fz), np.zeros_like(a), a, np.zeros_like(a), fy]))
    m = np.vstack(rows)
    if noise > 0:
        rng = np.random.Generator(np.random.PCG64(seed))
        lon = m[:, 2] == 0.0
        m[:, 3] += np.where(lon, rng.normal(0.0, noise, len(m)), 0.0)
        m[:, 4] += np.where(~lon, rng.normal(0.0, noise, len(m)), 0.0)
    if alpha_convention == "iso":
        m[:, 2] = -m[:, 2]
    return {col: m[:, i].copy() for i, col in enumerate(COLUMNS)}


def write_samples(path, samples: dict[str, np.ndarray], alpha_convention: str = "vdse", comment: str = "") -> None:
    """Write samples as CSV with the ``# alpha_convention = ...`` header (read by ``vdse fit-tire``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "w") as fh:
        fh.write(f"# alpha_convention = {alpha_convention}\n")
        for ln in comment.splitlines():
            fh.write(f"# {ln}\n")
        fh.write(",".join(COLUMNS) + "\n")
        for k in range(len(samples["fz"])):
            fh.write(",".join(repr(float(samples[c][k])) for c in COLUMNS) + "\n")


def datasheet_toml(car: Car) -> str:
    """The car's data sheet as a vehicle file: the [vehicle] section (every VehicleParams key) and the tire's
    relaxation length."""
    lines = [f"# Data sheet of car '{car.name}' ({car.description})", "[vehicle]"]
    for name in VehicleParams.__dataclass_fields__:
        lines.append(f"{name} = {float(getattr(car.vehicle, name))!r}")
    # the tire's data sheet: its lateral relaxation length (not identifiable from steady pure-slip samples)
    lines += ["", "[tire]", f"relaxation_length = {float(car.plant.relax_lat)!r}"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.sensor_sim.tire_rig", description=__doc__.splitlines()[0])
    ap.add_argument("--car", default=None, help="shipped car name or car file (default: paper_car)")
    ap.add_argument("--out", required=True, help="output CSV of pure-slip samples")
    ap.add_argument("--datasheet", default=None, metavar="FILE.toml",
                    help="also write the car's data sheet as a vehicle file ([vehicle] only)")
    ap.add_argument("--loads", default=None, help="comma-separated wheel loads [N] (default: 0.5-1.5 x static)")
    ap.add_argument("--noise", type=float, default=0.0, help="force noise standard deviation [N] (default 0)")
    ap.add_argument("--seed", type=int, default=0, help="noise seed")
    ap.add_argument("--alpha-convention", choices=CONVENTIONS, default="vdse", help="slip-angle sign convention")
    args = ap.parse_args(argv)
    try:
        car = load_car(args.car)
        loads = None
        if args.loads:
            try:
                loads = [float(x) for x in args.loads.split(",") if x.strip()]
            except ValueError:
                raise ConfigError(f"--loads must be comma-separated numbers, got {args.loads!r}") from None
        s = pure_slip_samples(car, loads, noise=args.noise, seed=args.seed, alpha_convention=args.alpha_convention)
        used = sorted(set(s["fz"].tolist()))
        write_samples(args.out, s, args.alpha_convention,
                      f"flat-track pure-slip samples of the plant tire of car '{car.name}' on mu = 1 "
                      f"(services/sensor_sim/tire_rig.py)\nloads [N]: {', '.join(f'{f:g}' for f in used)}; "
                      f"force noise {args.noise:g} N (seed {args.seed})")
        print(f"{car.name}: {len(s['fz'])} pure-slip samples at {len(used)} loads -> {args.out}", file=sys.stderr)
        if args.datasheet:
            Path(args.datasheet).parent.mkdir(parents=True, exist_ok=True)
            Path(args.datasheet).write_text(datasheet_toml(car))
            print(f"{car.name}: data sheet -> {args.datasheet}", file=sys.stderr)
    except ConfigError as e:
        print(f"tire_rig: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
