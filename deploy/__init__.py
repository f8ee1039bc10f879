"""Deployment: start the router, robots, diagnoser and recorder as processes, watch them, stop them."""
