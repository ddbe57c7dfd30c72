"""The server's live fit (``vhcap-server --fit``) on its worker thread: the same skeletons as fitted in the capture
loop, frames skipped rather than the loop stalled, and a frame it cannot fit logged rather than ending it."""

import threading
import time

import numpy as np
import pytest

from vhcap.fitter.body import BodyDims
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import FrameRecord
from vhcap.server.livefit import LiveFit, chain
from vhcap.synth.body import BodyShape
from vhcap.synth.motions import procedural_motion
from vhcap.tools.synthetic import body_frames

GRID = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=32)


class _Viewer:
    """What log_skeleton and the worker call on rerun: the logged joints per frame, and the thread's frame time."""

    def __init__(self) -> None:
        self.frame = None
        self.joints: dict[int, np.ndarray] = {}

    def set_time(self, name, *, sequence=None, timestamp=None):
        if name == "frame":
            self.frame = sequence

    def log(self, path, value):
        if path.endswith("/joints"):
            self.joints[self.frame] = value

    @staticmethod
    def Points3D(points, **_):
        return np.array(points)

    @staticmethod
    def LineStrips3D(strips, **_):
        return None

    @staticmethod
    def Clear(**_):
        return None


@pytest.fixture(scope="module")
def records() -> list[FrameRecord]:
    shape = BodyShape()
    poses = procedural_motion("wave", 30.0, 24, shape)
    occupancies, features = body_frames(poses, shape, GRID)
    return [FrameRecord(frame=f, status=0, trigger_time=1000.0 + f / 30, hull_rle=rle.encode(occ, GRID),
                        features3d=np.asarray(feat, np.float64), confidence3d=np.ones(5),
                        features2d=np.zeros((4, 5, 2), np.float32), confidence2d=np.zeros((4, 5), np.float32),
                        capture_times=np.zeros(4))
            for f, (occ, feat) in enumerate(zip(occupancies, features))]


def _fit(records, **kwargs) -> tuple[LiveFit, _Viewer]:
    viewer = _Viewer()
    fit = LiveFit(GRID, body=BodyDims(), rr=viewer, fps=30.0, **kwargs)
    # inline, the live view before it sets the frame's time (on the one thread there is)
    hook = chain(lambda record: viewer.set_time("frame", sequence=record.frame), fit)
    for record in records:
        hook(record)
    hook.close()
    return fit, viewer


def test_the_worker_fits_every_frame_as_the_capture_loop_would(records):
    threaded, seen = _fit(records, queue_frames=len(records))  # handed over at once here: room for all
    inline, expected = _fit(records, threaded=False)
    assert threaded.fitted == inline.fitted == len(records) and threaded.skipped == 0
    assert sorted(seen.joints) == [r.frame for r in records]  # each skeleton logged at its own frame's time
    for frame, joints in expected.joints.items():
        # the same fitter on the same frames in the same order, on another thread: the same arithmetic
        np.testing.assert_array_equal(seen.joints[frame], joints)
    assert np.isfinite(np.concatenate(list(seen.joints.values()))).all()


def test_a_fit_that_falls_behind_skips_frames_and_the_capture_goes_on(records):
    viewer = _Viewer()
    fit = LiveFit(GRID, body=BodyDims(), rr=viewer, fps=30.0, queue_frames=4)
    fit._lock.acquire()  # the worker stalls on its first frame, as a starved one would
    try:
        fit(records[0])
        deadline = time.monotonic() + 10
        while fit._queue.qsize() and time.monotonic() < deadline:  # the worker has taken it and waits
            time.sleep(0.001)
        # The capture loop hands eleven more over; were it to wait for the stalled worker, it would wait for ever.
        loop = threading.Thread(target=lambda: [fit(record) for record in records[1:12]], daemon=True)
        loop.start()
        loop.join(10)
        assert not loop.is_alive(), "handing frames over waited for the stalled fit"
    finally:
        fit._lock.release()
    fit.close()
    assert fit.skipped == 11 - 4  # the queue held four; the other seven were dropped, not waited for
    assert fit.fitted == 1 + 4
    assert sorted(viewer.joints) == [0, 1, 2, 3, 4]


def test_a_frame_the_fit_cannot_read_is_logged_and_the_next_ones_are_fitted(records, caplog):
    broken = FrameRecord(**{**records[3].__dict__, "hull_rle": b"not a hull"})
    fit, viewer = _fit([*records[:3], broken, *records[4:8]], queue_frames=8)
    assert "frame 3 could not be fitted" in caplog.text
    assert sorted(viewer.joints) == [0, 1, 2, 4, 5, 6, 7] and fit.fitted == 7
