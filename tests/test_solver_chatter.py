"""The solvers' own prints never reach the console: a hopeless state gives a status, not a flood."""

import ctypes
import logging
import os
import sys

import pytest
import torch

import torchship as ts
from torchship.mpc import MPCSolveWarning
from torchship.mpc._quiet import captured


def test_captured_takes_c_level_and_python_level_writes(capfd, caplog):
    libc = ctypes.CDLL(None)
    with caplog.at_level(logging.DEBUG, logger="torchship.mpc.solver"):
        with captured("demo"):
            os.write(2, b"raw fd 2\n")
            os.write(1, b"raw fd 1\n")
            libc.printf(b"buffered C stdio\n")  # sits in libc's buffer until flushed
            print("python stdout")
            print("python stderr", file=sys.stderr)
        libc.fflush(None)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    logged = caplog.text
    for text in ("raw fd 2", "raw fd 1", "buffered C stdio", "python stdout", "python stderr"):
        assert text in logged
    # the descriptors are back where they were
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"


def test_captured_restores_the_streams_when_the_body_raises(capfd):
    with pytest.raises(RuntimeError, match="boom"):
        with captured("demo"):
            os.write(2, b"inside\n")
            raise RuntimeError("boom")
    print("visible", file=sys.stderr)
    assert capfd.readouterr().err == "visible\n"


def test_a_state_at_50_m_per_s_gives_a_status_not_solver_prints(capfd):
    mission = ts.Mission.paper(0)
    mpc = ts.ScenarioTreeMPC.paper(mission, horizon=8)
    s = torch.as_tensor(mission.start).clone()
    s[3] = 50.0
    with pytest.warns(MPCSolveWarning, match="did not converge: status"):
        sol = mpc.value(s)
    assert sol.status != "converged"
    out, err = capfd.readouterr()
    for chatter in ("PIQP", "CasADi", "h_l[i]", "NaN detected"):
        assert chatter not in out and chatter not in err
