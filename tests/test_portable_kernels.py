"""The kernel-versus-reference tests once more, in a fresh process, as another machine would run them (issue 13).

With ``NUMBA_CPU_NAME=generic`` numba compiles every kernel for a baseline CPU of this architecture (on x86-64: no
AVX, no FMA, other vector widths) into an empty ``NUMBA_CACHE_DIR``, so nothing compiled for this machine is reused;
with ``NUMBA_DISABLE_JIT=1`` the kernels run as the Python they are written in, on numpy scalars. The tests promise
decisions away from their thresholds and numbers within tolerances derived from each problem's conditioning, not
bits (see tests/test_triangulate_kernel.py), so they must pass either way.

In the default run (some 50 s on a quiet 2-core machine): the triangulation kernel tests for the generic CPU (about
40 s, half of it compiling) and the cheaper kernel tests as plain Python (about 10 s), among them the RLE merge on the
runs. Marked slow (one to one and a half minutes): the other kernels for the generic CPU, and the rest as plain
Python. The pure-Python runs use smaller inputs (``VHCAP_SMALL_KERNEL_TESTS=1``), and leave out the tests on rendered
takes.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

TRIANGULATION = ["tests/test_triangulate_kernel.py"]
# The other kernel-versus-reference tests (those that need no rendered take), by kernel.
CARVE = [f"tests/test_carve.py::{name}" for name in (
    "test_projection_table_follows_the_rule_of_camera_project",
    "test_kernels_equal_the_plain_loop_on_random_grids_and_cameras", "test_empty_full_and_unseen_edges",
    "test_carver_writes_into_out_and_checks_its_inputs", "test_uint8_masks_of_any_nonzero_value_match_bool_masks")]
SEGMENT = [f"tests/test_segment.py::{name}" for name in (
    "test_labels_agree_exactly_with_the_reference", "test_range_ends_are_exact_on_ties",
    "test_ranges_match_trying_every_value", "test_drift_update_agrees_with_the_reference",
    "test_component_filter_agrees_with_scipy", "test_gain_samples_kernel_matches_numpy",
    "test_outline_refinement_kernels_match_the_whole_image_reference", "test_row_spans_kernel_matches_numpy")]
SHADOW = [f"tests/test_shadow.py::{name}" for name in (
    "test_vote_kernel_matches_the_plain_loop", "test_kernel_texture_test_is_the_whole_image_one_away_from_edges",
    "test_hull_refiner_kernels_match_plain_loops", "test_ratios_kernel_is_brightness_planes_at_the_in_between_pixels",
    "test_trim_kernel_matches_plain_loops",
    "test_background_brightness_follows_the_rows_that_changed",
    "test_shadow_test_keeps_the_backgrounds_and_equals_resolve_shadows")]
GVD = [f"tests/test_gvd.py::{name}" for name in (
    "test_simple_point_table_matches_the_definition", "test_kernels_match_slow_references")]
FITTER = ["tests/test_fit_kernels.py"]
RLE = ["tests/test_rle.py"]
GRID = ["tests/test_grid.py::test_centres_kernel_matches_its_numpy_reference"]
RENDER = ["tests/test_synth.py::test_render_labels_match_a_sphere_tracing_reference"]
EXTREMITIES = ["tests/test_extremities.py::test_the_kernel_is_its_reference"]


def run_pytest(tmp_path: Path, tests: list[str], *, jit: bool, extra: tuple[str, ...] = (), small: bool = False
               ) -> str:
    """Run ``tests`` in a fresh interpreter, for the generic CPU (``jit``) or as plain Python; assert that they pass,
    showing their output if not. Returns the output."""
    env = {key: value for key, value in os.environ.items()
           if key not in ("NUMBA_CPU_NAME", "NUMBA_CPU_FEATURES", "NUMBA_DISABLE_JIT", "VHCAP_SMALL_KERNEL_TESTS")}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba-cache")
    if jit:
        env["NUMBA_CPU_NAME"] = "generic"
        if small:  # the default run: every case, on smaller inputs (compiling is the half that cannot shrink)
            env["VHCAP_SMALL_KERNEL_TESTS"] = "1"
    else:
        env["NUMBA_DISABLE_JIT"] = "1"
        env["VHCAP_SMALL_KERNEL_TESTS"] = "1"
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra, *tests]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=900, check=False)
    output = done.stdout + done.stderr
    mode = "NUMBA_CPU_NAME=generic" if jit else "NUMBA_DISABLE_JIT=1"
    assert done.returncode == 0, f"{mode} {' '.join(command[1:])} exited {done.returncode}:\n{output[-12000:]}"
    assert " passed" in output and " skipped" not in output, output[-4000:]
    if jit:  # the kernels were compiled here, for the generic CPU, not loaded from this machine's cache
        assert any((tmp_path / "numba-cache").rglob("*.nbi")), f"nothing was compiled into the fresh cache:\n{output}"
    return output


def test_triangulation_kernel_tests_pass_for_a_generic_cpu(tmp_path):
    run_pytest(tmp_path, TRIANGULATION, jit=True, small=True)


@pytest.mark.slow
def test_triangulation_kernel_tests_pass_for_a_generic_cpu_at_full_size(tmp_path):
    run_pytest(tmp_path, TRIANGULATION, jit=True)


CHEAP_AS_PYTHON = ("random_rigs or edges or undistortion or layer2 or torso or slow_references or simple_point"
                   " or merge_encoded or kernel_is_its_reference")
# What each run is given (the plain-Python ones then pick by CHEAP_AS_PYTHON, or by its negation).
PYTHON_CHEAP = TRIANGULATION + FITTER + GVD + RLE + EXTREMITIES
GENERIC_OTHERS = CARVE + SEGMENT + SHADOW + GVD + FITTER + RLE + RENDER + GRID + EXTREMITIES
PYTHON_OTHERS = TRIANGULATION + FITTER + CARVE + SEGMENT + SHADOW + GRID + RLE


def test_cheap_kernel_tests_pass_as_plain_python(tmp_path):
    run_pytest(tmp_path, PYTHON_CHEAP, jit=False, extra=("-k", CHEAP_AS_PYTHON))


@pytest.mark.slow
def test_the_other_kernel_tests_pass_for_a_generic_cpu(tmp_path):
    run_pytest(tmp_path, GENERIC_OTHERS, jit=True)


@pytest.mark.slow
def test_the_other_kernel_tests_pass_as_plain_python(tmp_path):
    run_pytest(tmp_path, PYTHON_OTHERS, jit=False, extra=("-k", f"not ({CHEAP_AS_PYTHON})"))


def test_the_rle_merge_kernel_is_in_the_portable_runs():
    """The merge on the runs (``rle._merge_kernel``) is tested for the generic CPU and, in the default run, as plain
    Python: its tests are in tests/test_rle.py, given whole to both kinds of run, and picked by name for the cheap
    plain-Python one."""
    names = re.findall(r"^def (test_\w+)", (REPO / "tests" / "test_rle.py").read_text(), re.MULTILINE)
    assert len([name for name in names if "merge_encoded" in name]) >= 4, names
    assert RLE == ["tests/test_rle.py"]
    assert all(part in PYTHON_CHEAP and part in GENERIC_OTHERS and part in PYTHON_OTHERS for part in RLE)
    assert "merge_encoded" in CHEAP_AS_PYTHON.split(" or ")
