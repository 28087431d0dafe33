"""AION agents: perception features, policies, rewards, training and evaluation."""
