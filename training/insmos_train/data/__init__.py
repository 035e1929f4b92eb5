"""Data: SemanticKITTI readers and writers, boxes (the simulator is insmos_train/sim/)."""
