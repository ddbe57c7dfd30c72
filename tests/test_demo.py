"""vhcap demo's take: reused only when both the settings and the studio's code are the same."""

from __future__ import annotations

from vhcap.synth.studio import TakeSettings, studio_version
from vhcap.tools.demo import ensure_take


def test_the_demo_take_is_rendered_again_when_the_studio_changed(tmp_path):
    settings = TakeSettings(motion="wave", size=(80, 60), fps=10, frames=2, init_seconds=0.2, background_frames=3)
    take = ensure_take(tmp_path / "take", settings)
    truth = take / "truth.npz"
    assert (take / "studio_version.txt").read_text().strip() == studio_version()
    first = truth.stat().st_mtime_ns
    ensure_take(tmp_path / "take", settings)
    assert truth.stat().st_mtime_ns == first  # same settings, same studio: reused
    (take / "studio_version.txt").write_text("an-older-studio\n")
    ensure_take(tmp_path / "take", settings)
    assert truth.stat().st_mtime_ns != first  # rendered again
    assert (take / "studio_version.txt").read_text().strip() == studio_version()
