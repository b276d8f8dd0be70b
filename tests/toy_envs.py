"""Small gymnasium tasks registered for the tests (``env=gym env.id=toy_envs:<id>``): a point that moves by its
actions and is rewarded for staying near the origin, with a Box or a Discrete action space, and two tasks whose
spaces the package does not plan over."""

import gymnasium as gym
import numpy as np


class ToyPoint(gym.Env):
    """Box observation (position, velocity); the episode ends when the point leaves [-3, 3]."""

    def __init__(self, discrete: bool = False, image: bool = False, multi: bool = False):
        self.discrete = discrete
        shape = (8, 8, 3) if image else (2,)
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape, dtype=np.float32)
        if multi:
            self.action_space = gym.spaces.MultiDiscrete([3, 3])
        elif discrete:
            self.action_space = gym.spaces.Discrete(3)
        else:
            self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.state = np.zeros(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1.0, 1.0, 2)
        return self.state.astype(np.float32), {}

    def step(self, action):
        force = (int(action) - 1) if self.discrete else float(np.asarray(action).reshape(-1)[0])
        x, v = self.state
        v = 0.9 * v + 0.1 * force
        x = x + 0.1 * v
        self.state = np.array([x, v])
        return self.state.astype(np.float32), float(-x * x), bool(abs(x) > 3.0), False, {}


gym.register("ToyPoint-v0", entry_point=ToyPoint, max_episode_steps=40)
gym.register("ToyPointDiscrete-v0", entry_point=ToyPoint, kwargs={"discrete": True}, max_episode_steps=40)
gym.register("ToyPointImage-v0", entry_point=ToyPoint, kwargs={"image": True}, max_episode_steps=40)
gym.register("ToyPointMulti-v0", entry_point=ToyPoint, kwargs={"multi": True}, max_episode_steps=40)
