"""The README's API example runs as written, and its quick start matches .ci/run."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_api_example_runs():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S)
    assert block, "README has no python example"
    namespace: dict = {}
    exec(compile(block.group(1), "README.md", "exec"), namespace)  # noqa: S102 - our own README
    assert namespace["v"].status == "converged" and namespace["q"].ok
    grad = namespace["mpc"].theta.theta_h.grad
    assert grad is not None and bool(grad.isfinite().all())


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    test_line = next(line for line in readme.splitlines() if "pytest" in line and line.startswith("python3 -m venv"))
    command = test_line.split("&&")[-1].strip()
    assert command == "python -m pytest -q"
    assert command in ci
    assert "pip install -q torch==2.13.0" in ci and 'pip install -q -e ".[test]"' in ci
