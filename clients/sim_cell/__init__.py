"""A simulated robot cell (PyBullet): a KR6 R900 with a flange camera, a checkerboard, a cable on a table.

``scene`` builds and renders it and knows its truth, ``detectors`` turns its
images into the contract's detections with OpenCV, ``urdf`` writes the robot.
"""
