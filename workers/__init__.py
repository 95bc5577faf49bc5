"""Learning workers: the network, losses, rollouts and the A3C / demonstrator loops."""
