"""Ctrl-C and SIGTERM: a running ``torchship-train`` stops within 2 s in every phase with one
line saying what was interrupted, and ``--resume`` completes the run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from trainers import interrupt

EXIT_WITHIN_S = 2.0


class Run:
    """``python -m trainers ARGS`` in a subprocess (the installed package, or this tree through
    the inherited PYTHONPATH), its stderr collected as it comes."""

    def __init__(self, *args: str, ignore_sigint: bool = False) -> None:
        preexec = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if ignore_sigint else None
        self.proc = subprocess.Popen([sys.executable, "-m", "trainers", *args], env={**os.environ, "PYTHONFAULTHANDLER": "1"},
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=preexec)
        self._err = b""
        self.out = ""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while chunk := os.read(self.proc.stderr.fileno(), 65536):
            self._err += chunk

    @property
    def err(self) -> str:
        """stderr so far, progress bars' carriage returns as line breaks."""
        return self._err.decode(errors="replace").replace("\r", "\n")

    def wait_for(self, text: str, timeout: float = 240.0) -> None:
        t0 = time.monotonic()
        while text not in self.err:
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout:
                raise AssertionError(f"{text!r} not seen (exit {self.proc.poll()}):\n{self.err[-3000:]}")
            time.sleep(0.05)

    def stop(self, sig: int = signal.SIGINT) -> float:
        """Send ``sig``; the seconds until the process ended."""
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:  # show where it hangs (faulthandler is on in the child)
            self.proc.send_signal(signal.SIGABRT)
            self.proc.wait(timeout=30)
            self._finish_reading()
            raise AssertionError(f"still running 30 s after the signal:\n{self.err[-6000:]}") from None
        took = time.monotonic() - t0
        self._finish_reading()
        return took

    def finish(self, timeout: float = 600.0) -> int:
        self.proc.wait(timeout=timeout)
        self._finish_reading()
        return self.proc.returncode

    def _finish_reading(self) -> None:
        self._reader.join(10)
        self.out = self.proc.stdout.read().decode()

    def workers(self) -> list[int]:
        """The evaluation's worker processes: children running multiprocessing's spawn_main,
        or forked copies of the run (the same command line)."""
        out = []
        try:
            own = (Path("/proc") / str(self.proc.pid) / "cmdline").read_bytes()
        except OSError:
            return out
        for status in Path("/proc").glob("[0-9]*/status"):
            try:
                fields = dict(line.split(":\t", 1) for line in status.read_text().splitlines() if ":\t" in line)
            except OSError:
                continue
            if fields.get("PPid", "").strip() == str(self.proc.pid):
                cmdline = (status.parent / "cmdline").read_bytes()
                if b"spawn_main" in cmdline or cmdline == own:
                    out.append(int(status.parent.name))
        return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in state


def _config(tmp_path: Path, missions: int, workers: int, time_limit: float = 20.0, eval_missions: int = 1) -> str:
    path = tmp_path / "tiny.yaml"
    # theta^h = 1 (the tuned start), the tightening the exit times below were measured with: an
    # exit waits for the current solve to end, and solves differ between tightenings
    path.write_text(f"missions: {missions}\nmission: {{time_limit: {time_limit}}}\nmpc: {{horizon: 6}}\n"
                    f"theta: {{theta_h: 1.0}}\nevaluation: {{missions: {eval_missions}, workers: {workers}}}\n")
    return str(path)


def _last_line(text: str) -> str:
    return text.strip().splitlines()[-1]


@pytest.mark.slow
@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_in_training_stops_at_once_and_resume_completes(tmp_path):
    out = tmp_path / "run"
    run = Run("--config", _config(tmp_path, missions=2, workers=1, time_limit=40.0), "--out", str(out))
    run.wait_for("mission 2/2")  # mission 1 is checkpointed
    time.sleep(0.5)
    took = run.stop()
    line = _last_line(run.err)
    assert run.proc.returncode == 130, run.err[-3000:]
    assert took < EXIT_WITHIN_S, (took, run.err[-2000:])
    assert "Traceback" not in run.err
    assert line.startswith("torchship-train: interrupted (Ctrl-C) during training mission 2 of 2;"), line
    assert "holds 1 of 2 training missions" in line and f"torchship-train --resume {out}" in line
    assert sorted(p.name for p in (out / "checkpoints").glob("*")) == ["mission_001.pt"]  # no temporaries
    assert not (out / "summary.json").exists()

    resumed = Run("--resume", str(out), "--no-progress")
    assert resumed.finish() == 0, resumed.err[-3000:]
    assert f"resuming {out}: training mission 2 of 2 (1 done), then the evaluation" in resumed.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["missions"] == 2 and len(summary["eval_cost_final"]) == 1
    assert "Result (" in resumed.out and "improvement" in resumed.out


@pytest.mark.slow
@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_ctrl_c_in_the_evaluation_ends_the_workers_and_resume_evaluates(tmp_path):
    out = tmp_path / "run"
    # 2 x 12 evaluation missions: forked workers start at once, and the evaluation (~7 s on 2
    # cores) must outlast the search for them on a fast minute of the machine too
    run = Run("--config", _config(tmp_path, missions=1, workers=2, time_limit=30.0, eval_missions=12), "--out", str(out))
    run.wait_for("evaluation (2 processes)")
    t0 = time.monotonic()
    while len(workers := run.workers()) < 2 and time.monotonic() - t0 < 60:
        time.sleep(0.1)
    assert len(workers) >= 2, workers
    time.sleep(0.3)  # the workers are solving
    took = run.stop()
    assert run.proc.returncode == 130, run.err[-3000:]
    assert took < EXIT_WITHIN_S, (took, run.err[-2000:])
    line = _last_line(run.err)
    assert line.startswith("torchship-train: interrupted (Ctrl-C) during the evaluation;"), line
    assert "holds 1 of 1 training missions" in line
    assert "Traceback" not in run.err
    assert not any(_alive(pid) for pid in workers)  # ended, not left computing
    assert not (out / "summary.json").exists()

    resumed = Run("--resume", str(out), "--no-progress")
    assert resumed.finish() == 0, resumed.err[-3000:]
    assert "all 1 training missions done: the evaluation only" in resumed.err
    summary = (out / "summary.json").read_text()
    assert len(json.loads(summary)["eval_cost_final"]) == 12
    # the memory after mission 1, measured by the interrupted process, kept in the checkpoint
    assert list(json.loads(summary)["resources"]["rss_mb_after_mission"]) == ["1"]

    again = Run("--resume", str(out))
    assert again.finish() == 0
    assert "the run is complete (1 of 1 training missions, evaluated); nothing to do" in again.err
    assert (out / "summary.json").read_text() == summary and "Result (" in again.out


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process table in /proc")
def test_the_workers_of_a_killed_run_exit_with_it(tmp_path):
    """SIGKILL of the main process in training (as an out-of-memory kill does): no handler
    runs, so its evaluation workers must notice themselves, and exit."""
    out = tmp_path / "run"
    # 2 training missions and 2 x 8 evaluation missions: the initial theta's are in flight
    # beside the training, long before it ends
    run = Run("--config", _config(tmp_path, missions=2, workers=2, time_limit=40.0, eval_missions=8), "--out", str(out))
    run.wait_for("mission 1/2")
    t0 = time.monotonic()
    while not (workers := run.workers()) and time.monotonic() - t0 < 60:
        time.sleep(0.1)
    assert workers, run.err[-3000:]
    assert "evaluation (" not in run.err  # still training
    run.proc.kill()
    run.proc.wait(timeout=30)  # not its pipes: a surviving worker holds them open
    t0 = time.monotonic()
    while any(_alive(pid) for pid in workers) and time.monotonic() - t0 < 5.0:
        time.sleep(0.05)
    left = [pid for pid in workers if _alive(pid)]
    for pid in left:  # not to leave them computing after a failure
        os.kill(pid, signal.SIGKILL)
    assert not left, f"workers {left} of the killed run still alive 5 s later"


@pytest.mark.slow
@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("sig,code,name", [(signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")])
def test_a_run_started_with_sigint_ignored_still_stops(tmp_path, sig, code, name):
    """A shell without job control starts ``cmd &`` with SIGINT ignored; ``kill -INT`` on such a
    run did nothing at all before the handler was installed regardless."""
    out = tmp_path / "run"
    run = Run("--config", _config(tmp_path, missions=1, workers=1), "--out", str(out), ignore_sigint=True)
    run.wait_for("mission 1/1")
    time.sleep(0.5)
    took = run.stop(sig)
    assert run.proc.returncode == code and took < EXIT_WITHIN_S, (took, run.err[-3000:])
    assert _last_line(run.err).startswith(f"torchship-train: interrupted ({name}) during training mission 1 of 1;")


# ---------------------------------------------------------------------- in-process
def test_a_signal_in_a_deferred_section_is_raised_when_it_ends():
    with interrupt.handling():
        done = []
        with pytest.raises(interrupt.Interrupted):
            with interrupt.deferred():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)
                done.append("written")
        assert done == ["written"]


@pytest.fixture
def python_sigint_handler():
    """Python's own SIGINT handler, as in an interactive session.  A process started in the
    background by a non-interactive shell inherits SIGINT ignored, and Python then installs
    no handler of its own (``getsignal`` is ``SIG_IGN``)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_deferred_also_without_the_handler(python_sigint_handler):
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with pytest.raises(KeyboardInterrupt):
        with interrupt.deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_swallowed_interrupt_stops_the_trainer_after_the_solve():
    """An interrupt caught inside a solve (as a destructor or a C callback swallows one) is
    raised again by the trainer right after that solve."""
    from trainers.build import build_trainer
    from trainers.config import validate_config

    cfg = validate_config({"missions": 1, "mission": {"time_limit": 3.0}, "mpc": {"horizon": 6},
                           "evaluation": {"missions": 0}})
    trainer, _ = build_trainer(cfg)
    value = trainer.mpc.value
    calls = []

    def swallowing(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
            except KeyboardInterrupt:
                pass  # swallowed
        return value(*args, **kwargs)

    trainer.mpc.value = swallowing
    with interrupt.handling():
        with pytest.raises(interrupt.Interrupted):
            trainer.train()
    assert len(calls) == 3 and not trainer.records  # stopped after the third solve, mid-mission
    assert isinstance(trainer.mpc.theta.theta_h, torch.Tensor)


def test_an_interrupt_casadi_turns_into_a_failed_ipopt_solve_is_raised_by_check():
    """CasADi's IPOPT interface catches the KeyboardInterrupt of a Ctrl-C during a solve and
    returns a failed solve (``NonIpopt_Exception_Thrown``): the interrupt stays pending and
    :func:`interrupt.check` (the trainer calls it after every solve) raises it."""
    ca = pytest.importorskip("casadi")
    n = 3000
    x = ca.MX.sym("x", n)
    rosenbrock = ca.sum1(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
    solver = ca.nlpsol("s", "ipopt", {"x": x, "f": rosenbrock},
                       {"ipopt.print_level": 0, "print_time": 0, "ipopt.max_iter": 5000, "ipopt.tol": 1e-14})
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    with interrupt.handling():
        timer.start()
        try:
            solver(x0=[-1.2] * n)
        except KeyboardInterrupt:  # raised through: nothing to show here
            pytest.skip("this CasADi raises the interrupt itself")
        finally:
            timer.cancel()
        if interrupt.pending() is None:
            pytest.skip("the solve ended before the signal")
        assert not solver.stats()["success"]  # the interrupt became a failed solve ...
        with pytest.raises(interrupt.Interrupted):
            interrupt.check()  # ... and is raised after it


def test_an_interrupt_a_compiled_extension_swallowed_is_still_an_interrupt():
    """numba's dispatcher, interrupted while it compiles, raises 'SystemError: ... returned a
    result with an exception set' (seen in a fresh install): the run treats it as the
    interruption it is, and a SystemError of its own as an error."""
    stop = interrupt.Interrupted(signal.SIGINT)
    try:
        try:
            raise stop
        except interrupt.Interrupted as inner:
            raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from inner
    except SystemError as err:
        assert interrupt.behind(err) is stop
    interrupt.clear()
    assert interrupt.behind(SystemError("a bug of its own")) is None
    interrupt._pending = signal.SIGINT  # the handler ran; its exception was lost
    try:
        found = interrupt.behind(SystemError("returned a result with an exception set"))
        assert isinstance(found, interrupt.Interrupted) and found.signum == signal.SIGINT
    finally:
        interrupt.clear()
