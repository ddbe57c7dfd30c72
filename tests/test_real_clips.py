"""Real motion clips on the user's path (issues 16 and 17): CMU 131_01 (walking and turning, 279 frames after the init
pose) rendered on other bodies and on the clip's own skeleton, through `vhcap process` and the fit as `vhcap eval`
leads with them. Each case failed before the 3D half's identity checks (the session-12 table of BENCHMARKS.md, "Real
motion clips on the user's path"): a hand re-acquired on a foot's blob (13.0 cm), a front pair's point 40 cm off the
feet (14.1 cm), the head's and a hand's tracks exchanged (29.7 cm); and in two other looks, where the tracker swaps left
and right and the fit exchanges them back. Slow: about a minute a take to render and fit."""

from __future__ import annotations

import pytest
from conftest import render_cached, shared_clip

from vhcap.formats.take import Take
from vhcap.tools.score_fit import score_user

pytestmark = pytest.mark.slow


# Measured at b869a36 (machine C): 4.61, 4.51, 5.09 cm; at cdecde3 (the torso's wider yaw search) 4.69, 4.48, 4.88.
# The bounds leave room for the tracker's chaos near its gates (a take moves by 0.2-0.9 cm from small changes
# elsewhere) and still fail every one of the failures above.
@pytest.mark.parametrize("body, bound_cm", [("studio", 6.5), ("clip", 6.5), ("heavy", 7.0)])
def test_the_walking_clip_is_fitted_on_other_bodies(body, bound_cm):
    take = Take(render_cached(motion=str(shared_clip("131_01.bvh")), size=(320, 240), body=body))
    rows = {row.name: row for row in score_user(take)}
    mpjpe = rows["user_mpjpe_cm"].value
    assert mpjpe <= bound_cm, rows["user_mpjpe_cm"].note
    # every joint's median within 8 cm (the clip's own neck lies 8 cm below its shoulders, a convention vhcap's
    # skeleton does not share: 10.9 cm there, so it is left out for that body)
    joints = {name[len("user_joint_err_cm_"):]: row.value for name, row in rows.items()
              if name.startswith("user_joint_err_cm_")}
    if body == "clip":
        joints.pop("neck")
    worst = max(joints, key=joints.get)
    assert joints[worst] <= 8.0, (worst, joints[worst])


# Measured at the fit's exchange of swapped sides (machine C): 6.77 and 7.77 cm (7.31 and 7.19 at cdecde3, the wider
# yaw search); 14.04 and 11.77 before it, when the feet (charcoal, bending) and the hands (a cap: the face turns away)
# were fitted on the tracker's swapped labels.
@pytest.mark.parametrize("look, bound_cm", [("charcoal_navy", 9.0), ("cap_stripes_webcam", 9.0)])
def test_the_walking_clip_is_fitted_in_other_looks(look, bound_cm):
    from vhcap.synth.appearance import MATRIX

    take = Take(render_cached(motion=str(shared_clip("131_01.bvh")), size=(320, 240), appearance=MATRIX[look]))
    rows = {row.name: row for row in score_user(take)}
    assert rows["user_mpjpe_cm"].value <= bound_cm, rows["user_mpjpe_cm"].note
