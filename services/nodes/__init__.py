"""The long-running bus processes (controller, mission, recorder, replayer, router) and their parts."""
