"""The robot side of eyesync: a simulated cell's bridge that speaks only the contract over Zenoh.

- ``bridge``: one Zenoh session publishing Setup, joint states and detections, fetching the
  Estimate and keeping the history of the published ones;
- ``motion``: simulated time (250 Hz joint steps, a 50 Hz camera rendered at the true exposure
  time and stamped ``exposure - dt``) and the open-loop motions (holds, joint moves, camera paths);
- ``controller``: the parameters a run compensates, image points to line points, and the
  visual-feedback line follower (Lange & Hirzinger, Sect. I and II-C);
- ``phases``: the paper's three phases and the path and image errors of each run.
"""
