"""``ldmg fit``: scorers fit on a LeRobotDataset (see ldmg.integrations.lerobot.scorer)."""
