"""TAS-RL learners: SAC, Algorithm 1, the shield, the threshold tool and evaluation."""
