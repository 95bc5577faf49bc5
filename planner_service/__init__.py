"""The shallow MCTS demonstrator: a UCT planner over `env.step`, its service and client."""
