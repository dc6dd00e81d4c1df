"""Processes and clusters that clean up after themselves: a Ray cluster started by a
command runs in a temporary folder of its own, removed when the command ends."""

from __future__ import annotations

import os
import types
from pathlib import Path

import pytest

from stagrl.experiments import distributed


class _FakeRay(types.SimpleNamespace):
    """What ray_session calls of Ray: init (recording its arguments), shutdown."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__(calls=[], up=False, fail=fail)

    def is_initialized(self) -> bool:
        return self.up

    def init(self, **kwargs) -> None:
        self.calls.append(kwargs)
        if self.fail:
            raise ConnectionError("no cluster there")
        temp = kwargs.get("_temp_dir")
        if temp:
            Path(temp, "session_latest").mkdir()  # what Ray writes there
        self.up = True

    def shutdown(self) -> None:
        self.up = False


def test_a_started_cluster_gets_its_own_temp_folder_removed_on_exit(monkeypatch) -> None:
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ray = _FakeRay()
    monkeypatch.setattr(distributed, "import_ray", lambda: ray)
    with pytest.raises(KeyboardInterrupt):
        with distributed.ray_session(None):
            temp = ray.calls[0]["_temp_dir"]
            assert Path(temp, "session_latest").is_dir()
            raise KeyboardInterrupt  # interrupted: the folder goes all the same
    assert not os.path.exists(temp) and not ray.up


def test_a_reached_cluster_keeps_its_folder_and_a_failure_is_one_line(monkeypatch) -> None:
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    ray = _FakeRay()
    monkeypatch.setattr(distributed, "import_ray", lambda: ray)
    with distributed.ray_session("10.0.0.1:6379"):
        pass
    assert "_temp_dir" not in ray.calls[0] and ray.calls[0]["address"] == "10.0.0.1:6379"
    failing = _FakeRay(fail=True)
    monkeypatch.setattr(distributed, "import_ray", lambda: failing)
    with pytest.raises(ValueError, match="cannot start or reach Ray at 'nowhere:1': no cluster"):
        with distributed.ray_session("nowhere:1"):
            pass
    with pytest.raises(ValueError, match="a new local cluster"):
        with distributed.ray_session(None):
            pass
    assert not os.path.exists(failing.calls[-1]["_temp_dir"])  # removed on failure too
