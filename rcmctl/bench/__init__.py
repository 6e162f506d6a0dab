"""The timed loops behind `rcmctl bench` (library code, usable without the CLI).

Timings are printed as median, p99 and worst, never asserted in tests:
`timing` (helpers), `kinematics` (RcmKinematics, solve-init process), `control` (the
controller tick side by side with PlaCo).
"""
