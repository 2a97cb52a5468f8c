"""Shared fixtures: the skysep command line the Python results are checked against, and a
trained PPOA2C policy. ./test.sh sets SKYSEP_BIN; nothing here skips: a missing binary or
weights file fails the tests that need it, naming what is missing."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = pathlib.Path(__file__).resolve().parent / "data"
#: Weights trained by ./run.sh (seed 0, the shipped settings) for fleet A (configuration X) and
#: B (Y) on docs/experiments/frisco-steady.toml, by the build before 2026-12-25 (today's
#: ./run.sh gives docs/results/safety/weights/); docs/python.md says how they were made.
WEIGHTS_A = DATA / "ppoa2c-steady-s0-A.safetensors"
WEIGHTS_B = DATA / "ppoa2c-steady-s0-B.safetensors"
STEADY = ROOT / "docs" / "experiments" / "frisco-steady.toml"


@pytest.fixture(scope="session")
def skysep_bin() -> pathlib.Path:
    path = pathlib.Path(os.environ.get("SKYSEP_BIN", ROOT / "target" / "release" / "skysep"))
    assert path.is_file(), f"the skysep binary is not at {path} (build it: cargo build --release, or set SKYSEP_BIN)"
    return path


@pytest.fixture(scope="session")
def cli(skysep_bin, tmp_path_factory):
    """Runs ``skysep ARGS... --out DIR`` and returns DIR."""

    def run(*args: str) -> pathlib.Path:
        out = tmp_path_factory.mktemp("cli")
        proc = subprocess.run(
            [str(skysep_bin), *args, "--out", str(out)],
            capture_output=True,
            text=True,
            env={**os.environ, "SKYSEP_LOG": "warn"},
        )
        assert proc.returncode == 0, f"skysep {' '.join(args)} failed:\n{proc.stderr}"
        return out

    return run


@pytest.fixture(scope="session")
def weights() -> tuple[pathlib.Path, pathlib.Path]:
    for w in (WEIGHTS_A, WEIGHTS_B):
        assert w.is_file(), f"trained weights missing: {w}"
    return WEIGHTS_A, WEIGHTS_B


def read_json(path: pathlib.Path):
    return json.loads(path.read_text())
