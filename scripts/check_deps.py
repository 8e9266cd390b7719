"""Prove the package's dependency ranges resolve where its users are: Python 3.12 and 3.13, alone and
beside LeRobot 0.6 (whose torch pin is below the 2.13 the test machines use).

pip resolves each case with ``--dry-run`` for the target interpreter, reading wheel metadata only (the
multi-GB CUDA torch wheels are never downloaded), and the chosen versions are printed as JSON. Exits
non-zero if any case fails to resolve. Run by ``make check-deps``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LEROBOT = "lerobot==0.6.1"
CASES = [  # (python version, extra requirements)
    ("3.12", []),
    ("3.13", []),
    ("3.12", [LEROBOT]),
    ("3.13", [LEROBOT]),
]
SHOWN = ("torch", "numpy", "mujoco", "opencv-python-headless", "accelerate", "tokenizers", "lerobot")


def resolve(wheel: Path, python: str, extra: list[str], tmp: Path) -> dict:
    report = tmp / f"report-{python}-{len(extra)}.json"
    cmd = [
        sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
        "--python-version", python, "--only-binary=:all:", "--target", str(tmp / "target"),
        "--report", str(report), str(wheel), *extra,
    ]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    case = {"python": python, "with": extra, "seconds": round(time.monotonic() - t0, 1)}
    if proc.returncode != 0:
        errors = [line for line in proc.stderr.splitlines() if not line.startswith("WARNING")]
        return {**case, "ok": False, "error": "\n".join(errors[-6:])}
    chosen = {
        i["metadata"]["name"].lower(): i["metadata"]["version"]
        for i in json.loads(report.read_text())["install"]
    }
    return {**case, "ok": True, "versions": {k: chosen[k] for k in SHOWN if k in chosen}}


def main() -> int:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        had_build = (ROOT / "build").exists()
        subprocess.run(
            [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", str(ROOT), "-w", str(tmp)],
            check=True,
        )
        if not had_build:  # setuptools leaves its build tree in the checkout
            shutil.rmtree(ROOT / "build", ignore_errors=True)
        wheel = next(tmp.glob("traj2action-*.whl"))
        results = [resolve(wheel, py, extra, tmp) for py, extra in CASES]
    print(json.dumps({"check": "dependency ranges", "cases": results}, indent=2))
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
