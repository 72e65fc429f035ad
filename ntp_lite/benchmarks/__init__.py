"""Benchmarks and study scripts, shipped with the package (they run from any install).

Benchmarks (``python -m ntp_lite bench NAME``, or ``python -m ntp_lite.benchmarks.NAME`` for their flags) print each
figure next to a reference measured in the same run, as a ratio; they never assert: ``physics``, ``rollout``,
``train``, ``policy``, ``retarget``, ``evaluate``, ``study_cost`` (each study row's training and policy step against
the baseline row's). Study scripts print one row of a docs/research_log.md table
each: ``teacher_basin`` (the teacher under joint noise), ``student_lever`` (data → training → protocol, one recipe),
``calibrate_video_filter`` (the retargeting cost filter on noisy clips).
"""

BENCHMARKS = ("physics", "rollout", "train", "policy", "retarget", "evaluate", "study_cost")
