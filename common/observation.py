"""Layout of the policy's observation (eq. 1), shared by the environment that writes it and the policy that reads it.

Pile coordinates are normalised by the field: x, y relative to the field centre divided by POSITION_SCALE (half
the side of the 1.2 m training fields, for every field: a field of another size or read from a file keeps the
geometry the policy learned), z divided by HEIGHT_SCALE. Every observation is fixed-size: piles are padded to `max_piles` with a mask.

Keys and shapes (P = max_piles, L = n_local, batch dims in front):
- "piles"      (P, 3) float32  normalised pile tops; padding rows are zero.
- "pile_mask"  (P,)   bool     True for real piles.
- "knn"        (P, 5) int64    the 5 nearest other piles of each pile (computed once per episode); padding rows
                               point at themselves.
- "field_id"   (1,)   int64    identifies the pile field; equal for all frames of an episode, so the learner can
                               encode each distinct field once per minibatch.
- "local_idx"  (3, L) int64    for each swing leg (order TRIPODS[1 - c]), the L piles nearest to its box centre
                               at the current pose, nearest first (with RobotConfig.box_count > 1: ranked by the
                               nearest of its boxes, `Hexapod.box_metric`).
- "local_rel"  (3, L, 3) float32  those piles in the leg's box coordinates at the current pose (leg frame, relative
                               to the box centre, divided by the box half-size: inside the box iff all |.| ≤ 1),
                               the frame in which eq. (7) is simplest to learn. Always the principal box (box 0):
                               further boxes are fixed regions of this frame.
- "proprio"    (PROPRIO_DIM,) float32, the concatenation of PROPRIO_LAYOUT in order.
"""

from __future__ import annotations

HEIGHT_SCALE = 0.1
"""Metres per unit of normalised height."""
POSITION_SCALE = 0.6
"""Metres per unit of normalised x, y (and of the to_target and edge_dist entries)."""
KNN = 5
"""Neighbourhood size of the pile graph (§3.4: the 5 closest points)."""

PROPRIO_LAYOUT: tuple[tuple[str, int], ...] = (
    ("com", 3),  # CoM, normalised like the piles
    ("euler", 3),  # roll, pitch, yaw (rad)
    ("to_target", 2),  # (p_target - r_B)_xy / POSITION_SCALE
    ("target_dist", 1),  # |p_target - r_B|_xy / |p_init - p_target|_xy
    ("stance_rel", 9),  # stance footholds - CoM, world frame, / 0.3 m
    ("stance_box", 9),  # stance feet in their box coordinates at the current pose (inside iff all |.| ≤ 1)
    ("tripod", 1),  # c of §3.2 (0: legs 1, 3, 5 in stance)
    ("edge_dist", 4),  # CoM distance to the x_min, x_max, y_min, y_max field edges / POSITION_SCALE
    ("time", 1),  # step / max_steps
    ("rejections", 1),  # steps since the body last moved (rejected, or stalled: EnvConfig.count_stalls) / REJECTIONS_SCALE, at most REJECTIONS_CAP
)
REJECTIONS_SCALE = 10
REJECTIONS_CAP = 3.0
"""Not in the paper's state. A rejected step leaves the robot where it was (and a stalled one, whose move the
stance boxes cut to nothing, steps in place), so without this entry the observation repeats and a deterministic
(mean-action) policy repeats the action forever; with it the policy can try something else, as the sampled
policy does during training (a different input for each of the first 30 retries)."""
PROPRIO_DIM = sum(n for _, n in PROPRIO_LAYOUT)

ACTION_DIM = 8
"""ΔCoM (3), Δroll, Δpitch, and one foothold selector per swing leg (3), all in (-1, 1)."""
N_MOTION = 5
"""The first N_MOTION action entries are the CoM/attitude part (head O1); the rest the selectors (head O2)."""
