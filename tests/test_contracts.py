"""The documented contracts: every stage core is a :class:`StageCore`, and every public parameter of the
cores, their factories and the config classes is documented in numpydoc ``Parameters`` (python-control's
rule)."""
import dataclasses
import inspect
import re

import pytest

from services.common.params import TireParams, VehicleParams
from services.common.stage import StageCore
from services.mu_sp import core as mu_sp
from services.state_ckf import core as state_ckf
from services.tire_force_rls import core as rls
from vdse.estimator import Estimator

CORES = [rls.TireForceRLS, state_ckf.SRCKFStateFilter, state_ckf.ASRCKFStateFilter,
         mu_sp.SimilarityPrincipleFriction, mu_sp.SlipSlopeFriction]
FACTORIES = [rls.make_tire_force_estimator, state_ckf.make_state_filter, mu_sp.make_friction_estimator]
CONFIGS = [rls.RLSConfig, state_ckf.StateFilterConfig, mu_sp.FrictionConfig]


def _documented(doc: str) -> set[str]:
    """The names a numpydoc Parameters section documents (``a, b : type`` lines count each name)."""
    m = re.search(r"Parameters\n\s*-{3,}\n(.*?)(\n\s*(Returns|Raises|Examples|Notes|Yields)\n\s*-{3,}|\Z)", doc, re.S)
    if not m:
        return set()
    names = set()
    for line in m.group(1).splitlines():
        hit = re.match(r"\s{0,8}([A-Za-z_*][\w*, ]*?)\s*(:|$)", line)
        if hit and not line.startswith(" " * 9):
            names.update(n.strip().lstrip("*") for n in hit.group(1).split(","))
    return names


@pytest.mark.parametrize("cls", CORES, ids=lambda c: c.__name__)
def test_every_core_is_a_stage_core(cls):
    assert isinstance(cls(), StageCore)
    for name in ("initial_state", "step"):
        doc = inspect.getdoc(getattr(cls, name)) or ""
        params = [p for p in inspect.signature(getattr(cls, name)).parameters if p != "self"]
        assert set(params) <= _documented(doc), (cls.__name__, name, params)
        assert "Returns" in doc, (cls.__name__, name)


@pytest.mark.parametrize("fn", FACTORIES + CORES + [Estimator], ids=lambda f: f.__name__)
def test_factories_and_constructors_document_every_parameter(fn):
    doc = inspect.getdoc(fn) or ""
    params = [p for p in inspect.signature(fn).parameters if p != "self"]
    assert set(params) <= _documented(doc), (fn.__name__, set(params) - _documented(doc))


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_config_classes_document_every_field(cls):
    fields = {f.name for f in dataclasses.fields(cls)}
    missing = fields - _documented(inspect.getdoc(cls) or "")
    assert not missing, (cls.__name__, sorted(missing))


def test_vehicle_and_tire_fields_have_units():
    """The vehicle file's fields carry their unit beside them (params.py), so a user knows what to enter."""
    src = inspect.getsource(VehicleParams) + inspect.getsource(TireParams)
    for f in dataclasses.fields(VehicleParams):
        assert re.search(rf"{f.name}: .*#", src), f.name
