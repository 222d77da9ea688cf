"""PPO fine-tuning of a DAgger agent with the thesis reward (thesis 4.4.6, 4.5, 4.5.5 eq. 4.28-4.33).

* `training.ppo.env`: the gymnasium environment (one step = one onboard control tick) and the reward.
* `training.ppo.train`: Stable-Baselines3 PPO initialised from a DAgger checkpoint, validation on held-out
  layouts, checkpoints and resume, the ``agent.onnx`` export and the ``latentpilot-train-ppo`` CLI (not
  imported here, so that ``python -m`` runs it cleanly).
"""

from training.ppo.env import REWARD_TERMS, EnvConfig, LatentPilotEnv, RewardConfig, thesis_reward

__all__ = ["REWARD_TERMS", "EnvConfig", "LatentPilotEnv", "RewardConfig", "thesis_reward"]
