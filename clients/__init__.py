"""Programs that talk to the service: the command line, exports, and (later) the robot simulation."""
