"""Safety Gym's CarGoal1 and CarButton1 on MJX (`envs_mjx.make("car_goal1")`, `"car_button1"`); docs/safetygym.md."""

from envs_mjx.safetygym.tasks import CarParams, CarState, CarTask, make_car_button1, make_car_goal1

__all__ = ["CarParams", "CarState", "CarTask", "make_car_button1", "make_car_goal1"]
