import doctest
import importlib
import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

MODULES = [
    "torchrl_grader.graph",
    "torchrl_grader.discovery",
    "torchrl_grader.discovery.regression",
    "torchrl_grader.modules.base",
    "torchrl_grader.modules.world_model",
    "torchrl_grader.modules.baselines.ensemble",
    "torchrl_grader.modules.baselines.gnn",
    "torchrl_grader.modules.baselines.soft_mask",
    "torchrl_grader.modules.baselines.icil",
    "torchrl_grader.envs.multi_env",
    "torchrl_grader.modules.planners",
    "torchrl_grader.objectives.world_model_loss",
    "torchrl_grader.envs.model_based",
    "torchrl_grader.envs.exploration",
    "torchrl_grader.envs.transforms",
    "torchrl_grader.trainers.hooks",
    "torchrl_grader.trainers.event_replay",
    "torchrl_grader.trainers.checkpoint",
    "torchrl_grader.trainers.evaluation",
    "torchrl_grader.record",
    "torchrl_grader.modules.icin",
    "torchrl_grader.objectives.imitation",
    "grader_envs.chemistry",
    "grader_envs.crash",
    "grader_envs.stack",
    "grader_envs.unlock",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no runnable example"
    assert result.failed == 0


def test_public_api_names():
    import torchrl_grader

    for name in ("Node", "NodeLayout", "CausalGraph", "discover", "CausalWorldModel", "CausalWorldModelLoss",
                 "CausalModelEnv", "CausalMaskTransform", "CausalDiscoveryHook", "RandomShootingPlanner"):
        assert hasattr(torchrl_grader, name)


def test_editable_install_imports_grader_envs_from_envs_folder(tmp_path):
    out = subprocess.run([sys.executable, "-c", "import grader_envs, torchrl_grader; print(grader_envs.__file__)"],
                         cwd=tmp_path, capture_output=True, text=True, check=True).stdout.strip()
    assert pathlib.Path(out) == ROOT / "envs" / "__init__.py"


def test_wheel_install_imports_grader_envs(tmp_path):
    wheel_dir, target = tmp_path / "wheel", tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheel_dir), str(ROOT)],
                   check=True, capture_output=True, cwd=tmp_path)
    wheel = next(wheel_dir.glob("torchrl_grader-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    assert (target / "grader_envs" / "chemistry.py").exists() and not (target / "envs").exists()
    # PYTHONPATH comes before site-packages, whose editable-install finder is a fallback: the
    # wheel's copy must be the one imported.
    code = ("import grader_envs, gymnasium as gym; print(grader_envs.__file__); "
            "print(gym.make('grader/Chemistry-v0').unwrapped.node_layout.num_state)")
    env = dict(os.environ, PYTHONPATH=str(target))
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.split()
    assert lines[0].startswith(str(target)) and lines[1] == "5"


def test_every_public_class_has_a_runnable_example_in_the_doctested_modules():
    import inspect
    import pkgutil

    import grader_envs
    import torchrl_grader

    missing, untested = [], []
    for pkg in (torchrl_grader, grader_envs):
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            mod = importlib.import_module(info.name)
            for name in getattr(mod, "__all__", []):
                obj = getattr(mod, name)
                if inspect.isclass(obj) and obj.__module__ == mod.__name__:
                    if ">>>" not in (obj.__doc__ or ""):
                        missing.append(f"{mod.__name__}.{name}")
                    elif mod.__name__ not in MODULES:
                        untested.append(mod.__name__)
    assert not missing, f"public classes without a runnable example: {missing}"
    assert not untested, f"modules with examples that the suite does not run: {sorted(set(untested))}"


def test_readme_python_blocks_run(tmp_path):
    import re

    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    assert len(blocks) >= 2
    for i, code in enumerate(blocks):
        script = tmp_path / f"block{i}.py"
        script.write_text(code)
        res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path)
        assert res.returncode == 0, f"README python block {i} failed:\n{code}\n{res.stderr[-3000:]}"


def _project_text_files():
    for folder in ("torchrl_grader", "envs", "recipes", "benchmarks", "tests", "docs"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix in {".py", ".yaml", ".md"} and path.is_file():
                yield path
    yield ROOT / "README.md"


def _joined(text):
    # one line per text, comment markers of continued comment lines dropped
    return " ".join(re.sub(r"\n\s*(#|//)\s*", " ", text).split())


def test_docs_references_resolve():
    """Every ``docs/<name>.md`` a file cites exists, every relative markdown link resolves, and every
    ``docs/<name>.md, "Heading"`` citation names a bold paragraph heading or a section of that file."""

    cited = re.compile(r"docs/([\w-]+\.md)(?:'s)?,?\s*\(?\"([^\"]+)\"")
    problems = []
    for path in _project_text_files():
        text = path.read_text()
        for name in re.findall(r"docs/([\w-]+\.md)", text):
            if not (ROOT / "docs" / name).is_file():
                problems.append(f"{path.relative_to(ROOT)} cites missing docs/{name}")
        for name, heading in cited.findall(_joined(text)):
            target = ROOT / "docs" / name
            if target.is_file():
                doc = " ".join(target.read_text().split())
                if f"**{heading}" not in doc and f"# {heading}" not in doc:
                    problems.append(f"{path.relative_to(ROOT)} cites docs/{name}, \"{heading}\": no such heading")
        if path.suffix == ".md":
            for link in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
                if "://" not in link and not (path.parent / link).exists():
                    problems.append(f"{path.relative_to(ROOT)} links to missing {link}")
    assert not problems, "\n".join(problems)
