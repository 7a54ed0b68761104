"""Ctrl-C held back while code that swallows it runs (trimesh's optional imports), and delivered after."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

SWALLOWING = """
import os, signal, time
from e2e_segpose.interrupts import deferred_sigint

def swallow():  # what trimesh does around each optional import
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)  # the handler runs here
    except BaseException:
        print("swallowed")

try:
    with {context}:
        swallow()
    print("went on")
except KeyboardInterrupt:
    print("interrupted")
"""


def _run(context: str) -> str:
    code = SWALLOWING.format(context=context)
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    return done.stdout


def test_a_ctrl_c_inside_code_that_catches_everything_is_delivered_after_it():
    assert _run("deferred_sigint()") == "interrupted\n"
    assert _run("open(os.devnull)") == "swallowed\nwent on\n"  # without it, the run goes on


def test_the_modules_that_import_trimesh_hold_ctrl_c_back_while_they_do():
    for module in ("e2e_segpose/objects.py", "e2e_segpose/synth/render.py", "e2e_segpose/synth/embedded.py"):
        text = (REPO_ROOT / module).read_text()
        assert "with deferred_sigint():" in text and "\n    import trimesh\n" in text, module
        assert "\nimport trimesh\n" not in text, module
