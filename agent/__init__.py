"""The agent: the policy, its networks, Gaussian actions and input features, shared by training and the league."""
