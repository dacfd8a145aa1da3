"""Trajectories and their files: the in-memory containers (``trajectory``), rerun recordings
(``rrd``), MCAP files (``mcap_log``), reading either back (``replay``), what a log must hold
(``schema``) and atomic writes (``atomic``). Writers are imported on use (rerun and mcap are heavy)::

    from rbadv.recording.rrd import write_rrd
    write_rrd("logs/run/run.rrd", {"fem": traj}, {"mujoco/ball": rigid_traj})
"""
from rbadv.recording.trajectory import RigidTrajectory, Trajectory

__all__ = ["RigidTrajectory", "Trajectory"]
