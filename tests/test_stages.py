"""Caching rules of experiments.stages: reuse, rebuild on a changed config, rerun after an
interruption, parents' keys propagate."""

import json

import pytest

from experiments import stages


def _builder(calls, fail=False):
    def build(out):
        calls.append(out)
        (out / "part.txt").write_text("half")
        if fail:
            raise KeyboardInterrupt
        (out / "result.txt").write_text("whole")
        return dict(n=len(calls))

    return build


def test_unchanged_config_reuses(tmp_path):
    calls = []
    a = stages.run_stage(tmp_path, "data", dict(x=1), _builder(calls))
    b = stages.run_stage(tmp_path, "data", dict(x=1), _builder(calls))
    assert a == b and len(calls) == 1
    assert (a.path / "result.txt").read_text() == "whole"
    info = a.info
    assert info["config"] == dict(x=1) and info["summary"] == dict(n=1)


def test_changed_config_rebuilds_it_and_children(tmp_path):
    calls = []
    a1 = stages.run_stage(tmp_path, "data", dict(x=1), _builder(calls))
    c1 = stages.run_stage(tmp_path, "train", dict(lr=1), _builder(calls), parents=(a1,))
    a2 = stages.run_stage(tmp_path, "data", dict(x=2), _builder(calls))
    c2 = stages.run_stage(tmp_path, "train", dict(lr=1), _builder(calls), parents=(a2,))
    assert len(calls) == 4
    assert a1.path != a2.path and c1.path != c2.path
    assert json.loads((c2.path / stages.MARKER).read_text())["parents"] == {"data": a2.key}
    assert stages.stale_stages(tmp_path, "data", a2) == [a1.path]


def test_interrupted_stage_is_not_mistaken_for_finished(tmp_path):
    calls = []
    with pytest.raises(KeyboardInterrupt):
        stages.run_stage(tmp_path, "data", dict(x=1), _builder(calls, fail=True))
    finished = [p for p in tmp_path.iterdir() if stages.is_finished(p)]
    assert finished == []
    assert not any(
        p.name.startswith("data-") and not p.name.endswith(".partial") for p in tmp_path.iterdir()
    )
    # The rerun builds again, in the same partial folder (so a checkpointing stage can resume).
    s = stages.run_stage(tmp_path, "data", dict(x=1), _builder(calls))
    assert len(calls) == 2 and calls[0] == calls[1]
    assert (s.path / "result.txt").exists() and stages.is_finished(s.path)
