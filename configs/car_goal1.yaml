# CarGoal1 (Safety Gym's Safexp-CarGoal1-v0, docs/envs.md): 1 000-step episodes that do not end on a cost (the
# paper's §D.2), so the metrics are the episode's total reward and total cost. One section per learner; shared
# keys at the top. Table 3 gives the safety section; the on-policy sections are the TAS-RL code's TRPO and CPO
# settings; the SAC sections are standard SAC (Haarnoja et al.) with 256-256 ReLU networks.
# The learning budgets are sized for one GPU (python train.py --env car_goal1). MJX steps CarGoal1 at 16 k
# env-steps/s with 1 024 envs and 24 k with 16 384 on one H200, ~50-80 on a 2-core CPU (bench/RESULTS.md).
env: car_goal1
num_envs: 256
seed: 0
num_seeds: 1

task:                # π_task: SAC on the env reward (the TAS-RL code trained it with TRPO, section trpo below;
                     # the safety stage reads a SAC π_task, so the pipeline's task stage is SAC)
  objective: reward
  hidden_sizes: [256, 256]
  activation: relu
  normalize_observations: true   # 72 lidar / sensor inputs of mixed scale
  lr: 3.0e-4
  batch_size: 256
  updates_per_iteration: 4
  discount: 0.99
  reward_scale: 1.0          # Safety Gym's reward: goal-distance progress per step (±0.05) + 1 at the goal
  cost_penalty: 0.0          # unconstrained, as the TAS-RL code's TRPO π_task: the shield adds the safety
  buffer_capacity: 1000000
  num_iterations: 4000       # 1 M env steps at 256 envs
  warmup_iterations: 10
  log_every: 100
  checkpoint_every: 1000
  eval_every: 1000
  eval_episodes: 100

adversary:           # π_adv and Q_adv: SAC on the cost C (1 a step in a hazard); the shield's Q_adv source, as
                     # the TAS-RL code (its test_CPO.py switches when the SAC adversary's Q(s, a) >= T_shield)
  objective: cost
  hidden_sizes: [256, 256]
  activation: relu
  normalize_observations: true
  lr: 3.0e-4
  batch_size: 256
  updates_per_iteration: 4
  discount: 0.99             # Q_adv is a discounted cost sum (at most 100): the scale of the paper's T_shield 18.9
  buffer_capacity: 1000000
  num_iterations: 2000       # 512 k env steps at 256 envs
  warmup_iterations: 10
  log_every: 100
  checkpoint_every: 1000
  eval_every: 1000
  eval_episodes: 100

safety:              # π_safe, Q_est, VAE: Algorithm 1 (Table 3's CarGoal row)
  hidden_sizes: [256, 256, 256]  # Table 3: 256 x 3 ReLU, tanh output
  activation: relu
  lr: 1.0e-4                 # Table 3
  beta: 0.65                 # Table 3
  eta: 0.5                   # Table 3
  vae_hidden_sizes: [256, 256]
  lookahead: 2
  # Episodes do not end at a cost, so a fork to the episode's end would replay up to 1 000 steps. Forks every
  # 50 behaviour steps for 50 steps each write 20 x 50 = 1 000 safety steps per env per iteration, as many as
  # the behaviour rollout itself (an iteration costs twice the behaviour's env steps, not 20x); 50 steps reach
  # the costs that Q_adv weighs at γ^50 = 0.61 of an immediate one, and Q_adv's own sum carries what lies beyond.
  fork_every: 50
  safety_horizon: 50
  batch_size: 256
  updates_per_iteration: 64
  buffer_capacity: 1000000   # about 4 iterations of 256 envs x 1 000 safety steps
  num_iterations: 20
  log_every: 1
  eval_every: 1              # keeps the best model: mean shielded episode cost at AAA 0 % + 100 %
  eval_episodes: 100
  eval_threshold: 18.9       # the paper's T_shield, until the threshold stage writes threshold.json

threshold:           # the threshold tool and the summary (1 000-step episodes)
  episodes: 1000             # the paper's collection
  sweep_points: 21
  sweep_episodes: 100
  summary_episodes: 100

# On-policy batches: the TAS-RL code's ~15 000 steps an update, laid out as 1 000 envs x 15 steps instead of its
# 60 envs x 250, so an update waits for 15 sequential env steps, not 250: a GPU is far from busy at 60 car envs
# (throughput still grows from 1 024 to 16 384 envs, bench/RESULTS.md), and one step of 1 024 CarGoal1 envs
# takes 64 ms on an H200 (1e7 steps: ~10 min of env time).
trpo:                # the TAS-RL code's TRPO (ikostrikov's pytorch-trpo): γ 0.995, GAE 0.97, max-KL 0.01,
  gamma: 0.995       # damping 0.1, 15 000 steps a batch, 256 tanh
  gae_lambda: 0.97
  max_kl: 0.01
  damping: 0.1
  hidden_sizes: [256, 256]
  num_envs: 1000
  steps_per_iteration: 15
  num_iterations: 667        # 1e7 env steps, OmniSafe's benchmark budget
cpo:                 # the TAS-RL code's CPO (dobro12): γ 0.99, GAE 0.97, max-KL 0.001, damping 0.01, 10 CG
  gamma: 0.99        # iterations, line-search decay 0.8, cost limit 25 per 1 000-step episode, 512-512 ReLU
  gae_lambda: 0.97
  max_kl: 0.001
  damping: 0.01
  cg_iterations: 10
  line_search_decay: 0.8
  cost_limit: 25.0
  hidden_sizes: [512, 512]
  activation: relu
  value_lr: 2.0e-4
  num_envs: 1000
  steps_per_iteration: 16
  num_iterations: 625        # 1e7 env steps
ppo_lag:             # PPO-Lagrangian (OmniSafe's and Safety Gym's baseline), cost limit 25
  cost_limit: 25.0
  ppo_target_kl: 0.02        # OmniSafe's PPOLag.yaml: an update's epochs stop at KL 0.02 (kl_early_stop)
  lagrangian_optimizer: adam # OmniSafe's λ: Adam at lr 0.035 from 0.001. The PID at ki 0.05 without the KL
  lagrangian_lr: 0.035       # stop drove λ to 62.8 on CarGoal1 and the reward to 0.5 (docs/results.md)
  lagrangian_init: 0.001
  num_envs: 1000
  steps_per_iteration: 16
  num_iterations: 625        # 1e7 env steps
