"""The learning side: networks, the policy-consolidation cascade, PPO baselines, the trainer."""
