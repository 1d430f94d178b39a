"""The docs' measured figures are what their JSON says (bench/render_results.py --check), and the renderer
rewrites a block from its source."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _renderer():
    spec = importlib.util.spec_from_file_location("render_results", ROOT / "bench" / "render_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_results_block_matches_its_json():
    assert _renderer().main(["--check"]) == 0


def test_a_block_is_rendered_from_its_source(tmp_path, monkeypatch):
    rr = _renderer()
    src = tmp_path / "replay_speed.json"
    src.write_text(json.dumps({"command": "python bench/replay_speed.py", "machine": {"commit": "abc1234"},
                               "figures": {"replay_us_per_sample": 40.0, "replay_samples_per_s": 25000,
                                           "ukf_us_per_step": 200.0, "ratio_to_ukf": 0.2,
                                           "command_samples_per_s": 3000}}))
    monkeypatch.setitem(rr.SOURCES, "replay_speed", src)
    text = "a\n<!-- results:replay_speed -->\nold\n<!-- /results:replay_speed -->\nb\n"
    out = rr.render_text(text)
    assert "old" not in out and "25,000 samples/s" in out and "abc1234" in out and out.endswith("b\n")
    missing = tmp_path / "none.json"
    monkeypatch.setitem(rr.SOURCES, "replay_speed", missing)
    assert "not measured" in rr.render_text(text)


def test_the_commit_of_a_run_is_the_one_it_started_with(monkeypatch):
    """A long bench or analysis writes its JSON at the end: the commit it names is the one checked out when
    it first asked (its start), not the one checked out when it ends."""
    from vdse import benchinfo
    benchinfo.git_commit.cache_clear()
    first = benchinfo.git_commit()
    calls = []

    def git_gone(*args, **kwargs):          # were git asked again, the commit would read "?"
        calls.append(args)
        raise OSError("no git")
    monkeypatch.setattr(benchinfo.subprocess, "run", git_gone)
    assert benchinfo.git_commit() == first and benchinfo.machine()["commit"] == first and not calls
