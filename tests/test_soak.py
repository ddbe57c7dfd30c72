"""A short soak (one of each fault), in `pytest -m slow` since it takes 25 s of the default run's five minutes (the
killed client and server of tests/test_capture.py stay there); the long one is `vhcap soak --seconds 180`."""

from __future__ import annotations

import json

import pytest

from vhcap.tools.soak import SoakSettings, run_soak


@pytest.mark.slow
def test_a_short_soak_loses_no_frame_and_recovers_the_killed_server(tmp_path, take_factory):
    take = take_factory(motion="mix", size=(160, 120), frames=60)
    settings = SoakSettings(seconds=20, seed=1, fps=15, grid=32, client_kills=2, garbage_every=5, stall_seconds=3)
    report = run_soak(settings, tmp_path, take=take, say=lambda m: None)
    f = report.faults
    assert (f.client_kills, f.client_restarts, f.stalls, f.server_kills) == (2, 2, 1, 1), f.log
    assert f.garbage_messages >= 3 * 11
    first, second = report.sessions
    assert first["valid"] and second["valid"], report.sessions
    assert report.lost == 0 and first["gaps"] == second["gaps"] == 0, report.sessions
    # The killed server's journal became a recording, and the clients found the new server by themselves: over a
    # second of complete frames after the restart (a restarted client warms up for 2-4 s of the 20 first, more on a
    # cold numba cache; 29 complete frames were seen there, so the floor is one second, not two).
    assert first["recorded"] > 30 and second["complete"] > 15, report.sessions
    # The faults did something: frames went incomplete while a client was dead or stalled, and the clean
    # server dropped the garbage it was sent.
    assert first["incomplete"] + second["incomplete"] > 0 and second["bad_messages"] > 0, report.sessions
    assert first["session"] != second["session"]
    # Every fault heals: a stalled client catches up, a restarted one rejoins (about 2 s to start and warm up), so no
    # stretch of incomplete frames outlasts the stall or a restart by much.
    assert max(first["longest_incomplete_s"], second["longest_incomplete_s"]) < 8.0, report.sessions
    rows = {r.name: r.value for r in report.rows()}
    assert rows["soak_frames_lost"] == 0 and rows["soak_server_peak_rss_mb"] > 0
    assert json.loads((tmp_path / "soak.json").read_text())["faults"] == f.log
