"""Domain randomisation around identified values and DQN training (a later issue)."""
