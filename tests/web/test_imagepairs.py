"""The pair the status page shows: the newest pose pair, or the frames a job failed on."""

from __future__ import annotations

from pivotd.web.imagepairs import newest_pair


def test_the_newest_pose_pair() -> None:
    names = ["pose01_reference_x", "pose01_reference_y", "pose02_it0_x", "pose02_it0_y",
             "pose02_it1_x"]  # pose02_it1 has no y yet
    assert newest_pair(names) == ("pose02_it0", "pose02_it0_x", "pose02_it0_y")
    assert newest_pair(["residuals"]) is None


def test_a_failed_jobs_offending_frame_replaces_its_view() -> None:
    """305 at pose 2 in the x view: x shows the frame that failed, not pose 1's; y the
    newest pair's (the failure kept no y frame); both views failed: both."""
    names = ["pose01_reference_x", "pose01_reference_y", "motion_pose02_x_previous",
             "motion_pose02_x_current"]
    assert newest_pair(names) == ("pose02 (failed)", "motion_pose02_x_current",
                                  "pose01_reference_y")
    both = [*names, "motion_pose02_y_previous", "motion_pose02_y_current"]
    assert newest_pair(sorted(both)) == ("pose02 (failed)", "motion_pose02_x_current",
                                         "motion_pose02_y_current")
