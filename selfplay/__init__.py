"""The learning side: the policy-consolidation learner, PPO baselines, rollouts, the trainer."""
