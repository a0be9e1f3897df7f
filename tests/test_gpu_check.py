"""demos/gpu_check.sh run the way the GPU machine runs it, on this machine's CPU: no
virtual environment, Taichi installed from the wheels with ``pip install --no-index
--no-deps --target``, PYTHONPATH, Python 3.12 when there is one (else the Python under
this one), and the script's dry run (arch cpu, small sizes), every part of it."""
import glob
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / ".gpu-check"
HOST_PACKAGES = ("numpy", "matplotlib", "imageio", "tqdm", "rich", "colorama", "pytest", "hypothesis")
PARTS = ("install", "info", "copy", "same_seed", "bench", "big", "demo", "tests", "summary")

pytestmark = pytest.mark.slow


def _version(python: str) -> tuple[int, int] | None:
    try:
        out = subprocess.run([python, "-c", "import sys; print(*sys.version_info[:2])"], capture_output=True,
                             text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return tuple(int(x) for x in out.stdout.split()) if out.returncode == 0 else None


def interpreter() -> str:
    """Python 3.12 if this machine has one, else the Python this one is a venv of."""
    found = [shutil.which("python3.12")] + sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.12*/bin/python3.12")))
    for p in found:
        if p and _version(p) == (3, 12):
            return p
    base = Path(sys.base_prefix) / "bin" / f"python{sys.version_info[0]}.{sys.version_info[1]}"
    return str(base) if base.is_file() else sys.executable


def run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, **kw)


@pytest.fixture(scope="module")
def python():
    return interpreter()


@pytest.fixture(scope="module")
def wheels(python):
    """The carried wheels (wheels/) when they are for this Python, else the helper's
    download of them for it into .gpu-check/."""
    major, minor = _version(python)
    tag = f"cp{major}{minor}"
    if glob.glob(str(ROOT / "wheels" / f"taichi-1.7.4-{tag}-*.whl")):
        return ROOT / "wheels"
    folder = CACHE / f"wheels-{tag}"
    if not glob.glob(str(folder / "taichi-*.whl")):
        got = run(["bash", str(ROOT / "demos" / "gpu_wheels.sh"), str(folder)],
                  env=dict(os.environ, PYVER=f"{major}.{minor}"), timeout=600)
        if got.returncode not in (0, 2):
            pytest.skip(f"no taichi wheel for {tag} and demos/gpu_wheels.sh could not fetch one: {got.stderr[-300:]}")
    return folder


@pytest.fixture(scope="module")
def host_site(python):
    """What the GPU machine has installed (numpy, matplotlib, ...): the interpreter's
    own when it has them, else installed with --target from wheels into .gpu-check/
    (never into the interpreter). Returns the folder for PYTHONPATH, or None."""
    probe = "import " + ", ".join(HOST_PACKAGES)
    if run([python, "-c", probe]).returncode == 0:
        return None
    tag = "".join(map(str, _version(python)))
    site = CACHE / f"host-site-{tag}"
    if run([python, "-c", probe], env=dict(os.environ, PYTHONPATH=str(site))).returncode == 0:
        return site
    folder = CACHE / f"host-wheels-{tag}"
    got = run(["bash", str(ROOT / "demos" / "gpu_wheels.sh"), "--host-deps", str(folder), python], timeout=600)
    if got.returncode != 0:
        pytest.skip(f"{python} lacks {HOST_PACKAGES} and their wheels could not be fetched: {got.stderr[-300:]}")
    got = run([python, "-m", "pip", "install", "--quiet", "--no-index", "--no-deps", "--target", str(site),
               *map(str, folder.glob("*.whl"))], timeout=600)
    assert got.returncode == 0, got.stderr
    return site


def interpreter_files(python) -> dict[str, float]:
    """The interpreter's site-packages: every entry and its modification time."""
    purelib = run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
    return {p.name: p.stat().st_mtime for p in Path(purelib).iterdir()} if Path(purelib).is_dir() else {}


def check(out: Path, python, wheels, host_site, extra_env=(), args=("--dry-run",)):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TI_", "VIRTUAL_ENV"))}
    env["PATH"] = os.pathsep.join(p for p in env["PATH"].split(os.pathsep) if "venv" not in p)
    env.pop("PYTHONPATH", None)
    if host_site is not None:
        env["PYTHONPATH"] = str(host_site)
    env.update(PYTHON=python, WHEELS=str(wheels), SITE=str(out.parent / "site"),
               TI_OFFLINE_CACHE_FILE_PATH=str(out.parent / "ticache"), **dict(extra_env))
    return run(["bash", str(ROOT / "demos" / "gpu_check.sh"), *args, str(out)], env=env, cwd="/", timeout=600)


def verdicts(out: Path) -> dict[str, str]:
    lines = (out / "summary.txt").read_text().splitlines()
    return {line.split()[0]: line.split(None, 1)[1].rsplit(None, 1)[0].strip() for line in lines
            if line[:1].strip() and line.split()[0] in PARTS}


def test_the_dry_run_installs_from_the_wheels_and_passes_every_part(tmp_path, python, wheels, host_site):
    before = interpreter_files(python)
    out = tmp_path / "out"
    got = check(out, python, wheels, host_site)
    summary = (out / "summary.txt").read_text()
    log = (out / "gpu_check.log").read_text()
    print(summary)
    assert got.returncode == 0, summary + log[-3000:]
    assert verdicts(out) == {p: "ok" for p in PARTS}
    assert "every part passed (exit 0)" in summary
    # Taichi and dill come from the wheels, installed under SITE; the package from the tree
    site = tmp_path / "site"
    assert (site / "taichi" / "__init__.py").is_file() and (site / "dill" / "__init__.py").is_file()
    assert f"{site}/taichi/__init__.py" in log and f"{ROOT}/taichi_heaplets/__init__.py" in log
    assert interpreter_files(python) == before            # nothing written into the interpreter
    # the parts wrote what they say
    bench = json.loads((out / "bench.json").read_text())
    assert [r["N"] for r in bench["avalanche"]] == [32, 64] and [r["N"] for r in bench["tap"]] == [32]
    assert [r["N"] for r in json.loads((out / "bench_128.json").read_text())["avalanche"]] == [128]
    copy = json.loads((out / "copy.json").read_text())
    assert copy["copy_1d_GB_per_s"] > 0 and copy["copy_2d_GB_per_s"] > 0
    same = json.loads((out / "same_seed.json").read_text())
    assert same["ok"] and {p: v["verdict"] for p, v in same["precisions"].items()} == {"f32": "equal", "f64": "equal"}
    assert [t["k"] for t in same["precisions"]["f32"]["per_tap"]] == list(range(11))
    demo = json.loads((out / "demo" / "run.json").read_text())
    assert demo["status"] == "completed" and demo["k"] == 6
    assert not list((out / "demo").glob("*.mp4")) and not list((out / "demo").glob("*.gif"))
    assert (out / "demo" / "stills").is_dir()
    summ = json.loads((out / "summary.json").read_text())
    assert [a["N"] for a in summ["avalanche"]] == [32, 64, 128]
    # the tests ran on the asked arch; without imageio-ffmpeg the MP4 test skips, saying why
    assert "TI_ARCH=cpu" in log
    if run([python, "-c", "import imageio_ffmpeg"], env=dict(os.environ, PYTHONPATH=str(host_site or ""))).returncode:
        assert "skipped" in summary and "no ffmpeg: imageio-ffmpeg is not installed" in log
    assert "passed" in summary


def test_the_exit_status_names_the_failed_parts(tmp_path, python, wheels, host_site):
    out = tmp_path / "out"
    first = check(out, python, wheels, host_site, {"PARTS": "install"})
    assert first.returncode == 0, first.stdout
    # a demo with a bad scene value (bit 64) and a copy cut by its time limit (bit 16)
    got = check(out, python, wheels, host_site, {"PARTS": "copy demo", "DEMO_SET": "--set lattice.size=0",
                                                 "T_COPY": "1"})
    summary = (out / "summary.txt").read_text()
    assert got.returncode == 64 + 16, summary
    v = verdicts(out)
    assert v["copy"] == "TIMED OUT after 1s" and v["demo"] == "FAILED (exit 1)" and set(v) == {"copy", "demo"}
    assert "failed: copy demo (exit 80)" in summary
    assert "heaplets: error:" in (out / "gpu_check.log").read_text()
