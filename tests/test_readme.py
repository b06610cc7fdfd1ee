"""The README's examples run as written, its quick start matches .ci/run, and the user-facing
documents link only to files that exist and carry no work history (commit hashes, issue numbers)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_api_example_runs():
    blocks = _python_blocks()
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102 - our own README
    assert namespace["v"].status == "converged" and namespace["q"].ok
    grad = namespace["mpc"].theta.theta_h.grad
    assert grad is not None and bool(grad.isfinite().all())


def test_config_example_builds_the_experiments_mpc():
    from trainers.config import validate_config

    block = next(b for b in _python_blocks() if "build_mpc" in b)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own README
    cfg, mpc = validate_config(), namespace["mpc"]
    assert mpc.theta.theta_h.detach().numpy().tolist() == [[cfg.theta.theta_h] * 2] * 3
    assert len(namespace["missions"]) == cfg.missions and namespace["v"].ok


def test_pathwise_example_differentiates_the_closed_loop_step():
    """The README's pieces of the pathwise learner, after its API example: the next state has
    the plant's values and autograd to the state before (through the MPC's action and the
    plant's Jacobians)."""
    import torch

    blocks = _python_blocks()
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102 - our own README
    block = next(b for b in blocks if "transition_jacobians" in b)
    exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own README
    s, s_next, env = namespace["s"], namespace["s_next"], namespace["env"]
    assert torch.equal(s_next.detach(), env.state)
    ds = torch.autograd.grad(s_next[0], s, retain_graph=True)[0]
    assert bool(ds.isfinite().all()) and float(ds[0]) > 0.5  # x+ moves with x


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    test_line = next(line for line in readme.splitlines() if "pytest" in line and line.startswith("python3 -m venv"))
    command = test_line.split("&&")[-1].strip()
    assert command == "python -m pytest -q"
    assert command in ci
    assert 'pip install -q -e ".[test]"' in ci
    assert ci.index("ruff check .") < ci.index(command)  # the linter (pyproject's [tool.ruff]) first
    # the same torch install as the README's: PyTorch's CPU build
    torch_install = next(part.strip() for part in test_line.split("&&") if "torch==" in part)
    assert "--extra-index-url https://download.pytorch.org/whl/cpu" in torch_install
    assert torch_install.replace("pip install ", "pip install -q ", 1) in ci


def test_custom_theta_example_builds_an_mpc_with_that_theta():
    block = next(b for b in _python_blocks() if "ScenarioTreeMPC.paper(mission, theta=" in b)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own README
    mpc, theta = namespace["mpc"], namespace["theta"]
    assert mpc.theta is theta and bool((theta.theta_h == 1.0).all()) and bool((theta.omega == 100.0).all())
    learning = {name.split(".")[0] for name, p in theta.named_parameters() if p.requires_grad}
    assert learning == {"theta_h", "terminal_cost"}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_links_resolve(doc):
    text = doc.read_text()
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if "://" not in target:
            assert (doc.parent / target).exists(), f"{doc.name} links to missing {target}"
    for anchor_doc, anchor in re.findall(r"\]\(([^)#]*\.md)#([^)]+)\)", text):
        headings = (doc.parent / anchor_doc).read_text().splitlines()
        slugs = {re.sub(r"[^a-z0-9 -]", "", h.lstrip("#").strip().lower()).replace(" ", "-")
                 for h in headings if h.startswith("#")}
        assert anchor in slugs, f"{doc.name}: no heading #{anchor} in {anchor_doc}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_no_work_history_in_user_facing_text(doc):
    text = doc.read_text()
    hashes = [w for w in re.findall(r"\b[0-9a-f]{7,40}\b", text) if re.search(r"\d", w) and re.search(r"[a-f]", w)]
    assert not hashes, f"{doc.name}: commit-like hashes {hashes}"
    assert not re.search(r"\bissue \d|this session|#\d+\b", text, re.I), doc.name
