"""hiprehab: write an external planner for hiprehabd in Python.

    import hiprehab

    with hiprehab.connect("config/hiprehab.toml") as robot:   # the daemon's configuration
        robot.wait_enabled(timeout_s=30)
        report = robot.stream(fn, rate_hz=200, duration_s=16)  # fn(t) -> (pos, vel, acc)

``stream`` brings the robot from its pose to ``fn(0)`` (minimum-jerk approach), checks the whole
plan against ``[limits]`` before anything moves, paces the setpoints on an absolute grid and
supervises them: the daemon leaving Enabled, lost telemetry, rejected setpoints; the smooth
stop on SIGINT/SIGTERM and the re-entry after a stall are built in (docs/SETPOINT_API.md).
Exit codes (``exit_code_of``) are hiprehab-planner's: 0 done, 1 runtime, 2 refused, 3 another
publisher, 4 not Enabled, 5 the daemon left Enabled / stopped accepting, 130/143 signals.
"""

from .plan import Envelope, Plan, PlannerError, Reentry, SineExercise, StopRamp, Stopped, Trajectory, check_plan, load_config, min_jerk, sine
from .robot import Report, Robot, connect, exit_code_of
from .wire import PoseSetpoint, Telemetry, fault_names, layout

__version__ = "0.1.0"
__all__ = ["connect", "Robot", "Report", "exit_code_of", "PlannerError", "Stopped", "Trajectory", "Envelope", "sine", "min_jerk",
           "Plan", "StopRamp", "Reentry", "SineExercise", "check_plan", "load_config", "PoseSetpoint", "Telemetry", "fault_names", "layout"]
