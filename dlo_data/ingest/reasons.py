"""What each rejection reason means, in the words the summary, `--json` and the manifest use.

A reason key (`far_target`, `below_table`, ...) alone told a user nothing: 1,984 MuJoCo steps
came back as "far_target 1984" with no word of which bound, or how to change it. Every key a
reader or the pipeline can report is explained here once, with the rope-profile key (and
option) that moves its bound where there is one; `explain` never fails on a key it does not
know (it says to read the example instead).
"""

from __future__ import annotations

REASONS: dict[str, str] = {
    # actions (the step is dropped, the episode split there)
    "far_target": "a commanded target outside the table's workspace, |x| or |y| > "
                  "target_xy_max (rope-profile key target_xy_max, option --target-xy-max)",
    "target_height": "a commanded target height outside [target_z_min, target_z_max] "
                     "(keys target_z_min/target_z_max, options --target-z-min/--target-z-max)",
    "far_move": "a hand moves its segment further in the plane than max_move in one step "
                "(key max_move, option --max-move)",
    "idle_with_target": "a hand marked idle (link -1) with a finite target: idle hands must "
                        "have a NaN target",
    "bad_target": "a grasped hand whose target is not a finite 3-vector",
    "bad_index": "a grasp index outside the rope's points",
    "bad_action": "an action that cannot be read as a rope action (no delta or target, not "
                  "finite, a field of the wrong type)",
    "not_executed": "the rig reports the commanded hand did not execute",
    "rc_nonzero": "the rig reported a non-zero return code for the step",
    "no_hand": "a step in which neither hand acts",
    "mode_mismatch": "the recorded mode disagrees with which hands are active",
    "hook_error": "--action-hook raised or returned something that is not a schema action",
    "hook_dropped": "--action-hook returned None for the step",
    "bad_timestamps": "a tuple's t_obs/t_next that are not two finite times with t_next after "
                      "t_obs (or only one of them)",
    "duplicate": "a second copy of a tuple already read (same arrays)",
    # states (the state is dropped with the steps into and out of it; the episode splits)
    "nan_state": "a state with NaN or infinite values",
    "spacing": "neighbouring points further from segment_length than spacing_tolerance "
               "allows (keys segment_length/spacing_tolerance, options --segment-length/"
               "--spacing-tolerance)",
    "below_table": "a point below table_z_min (key table_z_min, option --table-z-min; "
                   "--z-offset lifts a recording whose table is not at z = 0)",
    "workspace": "a coordinate further than workspace_radius from the origin (key "
                 "workspace_radius, option --workspace)",
    "bad_shape": "a state that is not (N, 3) points, or N != 70 without --resample",
    "bad_dtype": "an array of a type that is not real numbers (complex, strings, objects)",
    # files and frames
    "unreadable": "a file that cannot be read or decoded",
    "too_large": "a file or array that declares more data than a rope recording holds",
    "not_a_file": "a path that is not a regular file (a FIFO, device or socket)",
    "missing_keys": "a file without the arrays this layout needs",
    "corrupt_image": "a colour or depth image that does not decode",
    "missing_depth": "a frame without its aligned depth image",
    "missing_image": "a frame whose image file is missing",
    "perception_fail": "perception found no rope it trusts in the frame",
    "track_jump": "the perceived rope disagrees with the recording's track (moved further "
                  "than the recorded actions allow)",
    "isolated_frame": "a good frame left without a neighbour (both around it were rejected)",
}


def explain(reason: str) -> str:
    """The one-line meaning of a rejection reason (every key readers report is listed)."""
    return REASONS.get(reason, "see the example below for what was wrong")
