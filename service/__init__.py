"""eyesync's service layer: messages, logs, graph building, the batch solve and the process."""
