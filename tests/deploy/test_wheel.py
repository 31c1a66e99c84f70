"""The package as a user installs it: ``pip wheel .``, installed into a fresh venv in a
temporary folder outside the checkout, runs the CLI with every data file it needs.

How the venv gets its dependencies (the honest, robust choice for a test on a machine
whose registry may be slow): a fresh ``python -m venv`` (no system site-packages) gets the
wheel with ``pip install --no-deps`` first, and only then a ``.pth`` line pointing at the
running interpreter's site-packages for the third-party dependencies. The shared env holds
swarmsight only as an editable finder that a ``.pth``-added directory never activates, and
the test asserts every swarmsight module is imported from the fresh venv. The full
dependency install from the registry is ``python tests/deploy/test_wheel.py --full``
(what CI runs, with ``--demo`` for ``swarmsight demo`` from the wheel).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("agent", "ground", "protocol", "sim_bridge", "deploy", "bench")
_IGNORE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__",
                                 ".*_cache", "runs", "out", ".numba_cache")


def build_wheel(dest: Path) -> Path:
    """``pip wheel . --no-deps`` of a copy of the checkout (the checkout stays clean)."""
    src = dest / "src"
    shutil.copytree(ROOT, src, ignore=_IGNORE)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "-w", str(dest),
                        "--no-deps", "-q"], capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"pip wheel failed:\n{r.stdout}\n{r.stderr}")
    return next(dest.glob("swarmsight-*.whl"))


def _clean_env() -> dict[str, str]:
    """The environment without PYTHONPATH/VIRTUAL_ENV: nothing of the checkout is seen (its
    ``swarmsight.egg-info`` would even make pip think the package is installed)."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}


def make_venv(wheel: Path, where: Path, full: bool = False) -> Path:
    """A fresh venv at ``where`` with ``wheel`` installed; returns its ``bin`` folder.
    ``full``: dependencies from the package registry; else the running interpreter's
    site-packages serves them through a ``.pth`` line added after the install."""
    env = _clean_env()
    subprocess.run([sys.executable, "-m", "venv", str(where)], check=True, timeout=300, env=env)
    bindir = where / "bin"
    py = bindir / "python"
    cmd = [str(py), "-m", "pip", "install", "-q", str(wheel)]
    subprocess.run(cmd if full else [*cmd, "--no-deps"], check=True, timeout=3600, env=env,
                   cwd=where)
    if not (bindir / "swarmsight").exists():
        raise RuntimeError(f"installing {wheel.name} made no swarmsight command")
    if not full:
        site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()"
                               "['purelib'])"], capture_output=True, text=True, env=env,
                              check=True).stdout.strip()
        (Path(site) / "_shared_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return bindir


def run(bindir: Path, *args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run a command of the venv in ``cwd`` with no PYTHONPATH (nothing from the checkout)."""
    env = _clean_env()
    env["PATH"] = f"{bindir}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run([str(bindir / args[0]), *args[1:]], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path, Path]]:
    """``(wheel, venv bin folder, a working folder outside the checkout)``."""
    base = tmp_path_factory.mktemp("wheel")
    try:
        wheel = build_wheel(base)
    except RuntimeError as exc:
        if "Could not find a version" in str(exc) or "No matching distribution" in str(exc):
            pytest.skip(f"the build backend (setuptools) cannot be fetched: {exc}")
        raise
    bindir = make_venv(wheel, base / "venv")
    work = base / "work"
    work.mkdir()
    assert ROOT not in work.parents
    yield wheel, bindir, work


def test_wheel_carries_every_data_file(venv) -> None:
    wheel, _, _ = venv
    names = set(zipfile.ZipFile(wheel).namelist())
    data = [p.relative_to(ROOT).as_posix() for pkg in PACKAGES for p in (ROOT / pkg).rglob("*")
            if p.is_file() and p.suffix not in (".py", ".pyc", ".md") and
            "__pycache__" not in p.parts]
    assert "deploy/missions/triangle3.yaml" in data and \
        "agent/vision/data/rootsift_pca32.npz" in data
    missing = sorted(set(data) - names)
    assert missing == [], f"add their patterns to [tool.setuptools.package-data]: {missing}"
    assert not [n for n in names if n.startswith("tests/")]


def test_wheel_cli_runs_outside_the_checkout(venv) -> None:
    _, bindir, work = venv
    r = run(bindir, "swarmsight", "--help", cwd=work)
    assert r.returncode == 0, r.stderr
    for cmd in ("demo", "launch", "sim", "agent", "ground", "mission"):
        assert f"  {cmd} " in r.stdout
    r = run(bindir, "swarmsight", "mission", "triangle3", cwd=work)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("triangle3: 3 vehicles, dim 2, 3 edges")
    r = run(bindir, "swarmsight", "mission", "--schema", cwd=work)
    assert r.returncode == 0 and json.loads(r.stdout)["title"] == "swarmsight mission file"
    r = run(bindir, "swarmsight", "mission", "nope", cwd=work)
    assert r.returncode == 2 and "bundled:" in r.stderr and "grid9" in r.stderr
    r = run(bindir, "swarmsight", "demo", "--help", cwd=work)
    assert r.returncode == 0 and "--port-offset" in r.stdout
    probe = ("import agent.vision.features as f, protocol.mission as m, deploy.cli, json;"
             "print(json.dumps({'mission': m.__file__, 'features': f.__file__, "
             "'missions': sorted(p.name for p in m.MISSIONS_DIR.iterdir()), "
             "'basis': f.DEFAULT_BASIS.is_file()}))")
    r = run(bindir, "python", "-c", probe, cwd=work)
    assert r.returncode == 0, r.stderr
    where = json.loads(r.stdout)
    venv_root = bindir.parent
    for key in ("mission", "features"):
        assert Path(where[key]).is_relative_to(venv_root), where  # the wheel, not the checkout
    assert where["basis"] and "mission.schema.json" in where["missions"]
    assert "triangle3.yaml" in where["missions"]


def test_wheel_simulator_runs_outside_the_checkout(venv) -> None:
    from sim_bridge.simulator import find_free_port_base

    _, bindir, work = venv
    r = run(bindir, "swarmsight", "sim", "--mission", "grid9", "--render", "off", "--no-zenoh",
            "--gcs", "none", "--duration", "2", "--port-base", str(find_free_port_base(9)),
            "--out", str(work / "sim"), cwd=work, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "grid9, 9 vehicles" in r.stdout and "GCS off" in r.stdout
    assert (work / "sim" / "truth.jsonl").stat().st_size > 1000


def main(argv: list[str] | None = None) -> int:
    """CI: build the wheel, install it in a fresh venv, run the CLI (and ``demo``)."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--full", action="store_true",
                    help="install the dependencies from the package registry too")
    ap.add_argument("--demo", action="store_true", help="also run `swarmsight demo`")
    ap.add_argument("--port-offset", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=None, help="work folder (default: a temp dir)")
    args = ap.parse_args(argv)
    import tempfile

    base = args.dir or Path(tempfile.mkdtemp(prefix="swarmsight-wheel-"))
    base.mkdir(parents=True, exist_ok=True)
    wheel = build_wheel(base)
    bindir = make_venv(wheel, base / "venv", full=args.full)
    work = base / "work"
    work.mkdir(exist_ok=True)
    steps = [("swarmsight", "--help"), ("swarmsight", "mission", "triangle3")]
    if args.demo:
        steps.append(("swarmsight", "demo", "--headless", "--port-offset", str(args.port_offset),
                      "--out", str(work / "demo")))
    for step in steps:
        r = run(bindir, *step, cwd=work, timeout=1800)
        print(json.dumps({"step": " ".join(step), "rc": r.returncode,
                          "tail": (r.stdout + r.stderr).strip().splitlines()[-3:]}), flush=True)
        if r.returncode != 0:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
