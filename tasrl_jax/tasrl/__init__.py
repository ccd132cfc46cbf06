"""TAS-RL (Algorithm 1): the safety policy π_safe, its critic Q_est and the VAE look-ahead model."""
