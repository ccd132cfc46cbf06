# Navigation 1 (the paper's App. D.1, docs/envs.md): the corridor. One section per learner; shared keys at the top.
# Defaults are the paper's Table 3 and the public configs; every change from them says why. Measurements behind the
# choices: docs/results.md ("Why the configs differ from the paper").
env: nav1
num_envs: 128        # parallel envs per seed, sized for a 2-core CPU (train.py --num-envs 256 works too)
seed: 0
num_seeds: 1         # train.py --seeds 4 trains four seeds at once (vmap)

task:                # π_task: SAC on the env reward
  objective: reward
  # Added: 3 seeds in one vmap, the one with the higher deterministic success is π_task (SACConfig.candidates;
  # the baselines train as many, each the task section's SAC). One SAC run at this budget can stall between the
  # walls, reaching neither goal nor wall: seeds 1 and 2 of a 3-seed 128-env run on the AMD CPU did (0.00 success,
  # 0.00 violations), while 5 of the 6 candidates of those two seeds reached the goal (docs/results.md).
  candidates: 3
  hidden_sizes: [128, 128]   # public config
  activation: relu
  # Raw (x, y) in: dividing by the env's observation_scale (50, 5) made nav SAC learn slower
  # (nav2: 0 of 6 seeds reached the goal in 1000 iterations with it, 2 of 2 without).
  normalize_observations: false
  lr: 1.0e-4                 # public config
  alpha_lr: 3.0e-4
  # Changed from SAC's usual 1.0 (the paper gives none): with reward_scale below a step is worth ~0.5 and
  # α = 1 would let entropy dominate; α is learned from 0.1 on (it ends near 0.03).
  initial_alpha: 0.1
  # Changed from 64: 128 envs write 128 transitions per iteration and 4 updates of 256 replay each one
  # 8 times on average (one-env SAC with batch 64 replays each ~64 times over a long run, but needs
  # ~1e5 sequential updates); larger batches cost little more per update on the CPU and less noise.
  batch_size: 256
  updates_per_iteration: 4
  discount: 0.99             # public config
  tau: 0.005                 # public config
  # Added: rewards are -distance (~-50 a step at the start, returns ~-1400); scaling by 0.01 keeps Q
  # near O(10) so Adam at lr 1e-4 can fit it. The optimal policy does not change (α is learned).
  reward_scale: 0.01
  # Added: the env ends an episode on a violation, so with -distance rewards a crash stops the cost
  # stream and unpenalised SAC learns to drive into the nearest wall (measured on nav1 with this file
  # and cost_penalty=0: 100 % of deterministic episodes violate after ~6 steps, 0 % succeed, on both
  # seeds of a 2-seed run; docs/results.md). In the original
  # env the obstacle is absorbing and the agent keeps paying -distance until the horizon: ~50 x 100 =
  # 5000 from the start. The penalty charges that once, so reaching the goal is optimal again.
  cost_penalty: 5000.0
  buffer_capacity: 200000    # every transition of the run (193k) fits
  num_iterations: 1500       # 193k env steps, 6000 updates
  warmup_iterations: 10      # 1280 uniform random steps before the first update
  log_every: 100
  checkpoint_every: 500
  eval_every: 500
  eval_episodes: 100

adversary:           # π_adv, Q_adv: SAC on the cost C (1 on a violation)
  objective: cost
  # Added: 3 seeds in one vmap, the one with the most violations is π_adv (SACConfig.candidates).
  # SAC on the sparse cost is seed-fragile: 1 of 3 GPU seeds collapsed to 0 % violations (docs/results.md).
  candidates: 3
  hidden_sizes: [512, 512]   # public config
  activation: relu
  normalize_observations: false  # as the task
  lr: 3.0e-4                 # public config
  # Changed from 3e-4 (the usual SAC value, for ~1e6 updates): in ~1000-2000 updates α must get from
  # 0.1 to its equilibrium, and Adam moves log α by at most alpha_lr a step. At 3e-4 α stayed near 0.1,
  # the entropy bonus (~0.1 x 1.2 a step over ~60 discounted steps) outweighed the single C = 1, and one
  # nav2 seed ended near-uniform: 99 % violations deterministic but 32 % sampled. At 1e-3 both nav2
  # seeds reach 100 % either way (docs/results.md).
  alpha_lr: 1.0e-3
  initial_alpha: 0.1         # changed from 1.0: C is at most 1 per episode; α = 1 would swamp it
  batch_size: 256            # changed from 64: see task
  updates_per_iteration: 4   # changed from 2 with tau: twice the critic steps for the same env steps
  discount: 0.99             # public config
  # Changed (Q_adv is the shield's critic, read against T_shield): tau 0.05 instead of the public config's 0.005,
  # and no entropy bonus in the critic's target (entropy_backup below), so that Q_adv is pi_adv's
  # discounted violation probability, fitted within this run's few thousand updates. With tau 0.005
  # a bootstrap step takes ~200 updates to reach the target: after nav1's 800 updates Q_adv along
  # pi_adv's own 4-step path into the wall read -2.2 ... 0.6 (true ~0.97 ... 1); with these two
  # changes it reads 0.67 -> 1.03 along an 18-step path and the threshold rule picks 0.83 on nav1
  # (paper 0.8; docs/results.md, 'calibrated Q_adv').
  tau: 0.05
  entropy_backup: false
  # Added: half the adversary's training episodes start anywhere in the free space (evaluation ones at
  # the real start). From the start pi_adv always heads for the same wall, so a Q_adv trained on its
  # path alone knows nothing of the others: seed 0 rated every action at (-50, 4), next to the upper
  # wall, 0.52-0.57, pi_safe minimising it ran into that wall in every episode (safety ratio 0.00,
  # 15 iterations). With these starts pi_adv heads for the nearest wall, Q_adv is 0.9-1.1 beside
  # both, and seeds 0, 1 and 2 gave 0 shielded violations at AAA 0 % and 100 % (docs/results.md).
  exploring_starts: 0.5
  buffer_capacity: 200000
  num_iterations: 400        # 52k env steps, 1600 updates
  warmup_iterations: 10
  log_every: 50
  checkpoint_every: 200
  eval_every: 200
  eval_episodes: 100

safety:              # π_safe, Q_est, VAE: TAS-RL's Algorithm 1 (Table 3)
  hidden_sizes: [512, 512]   # Table 3
  activation: relu
  # Changed: Table 3 says 3e-6 and the public config 3e-5, both tuned for ~1e4 single-env updates;
  # with 20 iterations x 64 updates (1280 updates) neither moves π_safe measurably, and 3e-4 is the
  # value our measured runs (docs/results.md) used.
  lr: 3.0e-4
  beta: 0.7                  # Table 3 (the public config has 0.8)
  eta: 0.5                   # Table 3
  vae_hidden_sizes: [256, 256]  # not in Table 3; the public code's VAE is small
  vae_lr: 1.0e-3
  vae_beta_kl: 0.0           # Algorithm 1's VAE: 0 reproduces the public code (a deterministic auto-encoder)
  critic_lr: 3.0e-4
  lookahead: 2               # m, Algorithm 1's look-ahead
  # Changed from "next_obs" (Algorithm 1, the public code), as the maze: the look-ahead starts at VAE(s, a) for
  # Q_est's sampled a, so the target sees where that action leads, not only Q_adv(s, a). On an H200's three
  # seeds (two sets of task, adversary and threshold) one π_safe of each set fell at iteration 6-8 and
  # stayed unsafe to the end with "next_obs" and the uniform rows; with "model" and clipped samples none
  # of the six fell below 0.97 after iteration 5 in 40 (docs/safety_stability.md, fifth section).
  lookahead_from: model
  # Changed from the public code's unclipped Gaussian, as the maze: π_safe's samples are clipped into the
  # action box before Q_est, Q_adv or its loss read them, so no critic is read where it only extrapolates.
  clip_samples: true
  # Changed from Algorithm 1 (every Q_est regression action a ~ π_safe): half of them uniform in the action
  # box. From π_safe's samples alone (std ~0.08) Q_est did not learn how the risk depends on the action,
  # and π_safe, which follows Q_est's action slope, fell from safety ratio 1.00 to 0.00-0.18 at iterations
  # 10-13 and 19 (seed 1) and 7, 15 and 17-19 (seed 2), driving into a wall from the start; with 0.5 no
  # such fall after iteration 4 in 40 iterations on seeds 0-2 on the CPU; on an H200's three seeds one
  # π_safe stayed unsafe for most of 40 iterations with it and the look-ahead from s', which
  # lookahead_from above fixes (docs/safety_stability.md).
  critic_uniform_actions: 0.5
  fork_every: 1              # fork at every behaviour step, as the paper
  # Changed from batch 64 and 2 updates per behaviour episode (public code): one iteration forks
  # num_envs x 100 states and writes up to ~1.3 M transitions, so 64 updates of 256 per iteration.
  batch_size: 256
  updates_per_iteration: 64
  # Changed from 1 M: with 256 envs one iteration writes up to 256 x (100 + 99 + ... + 1) = 1.29 M
  # transitions (1.18 M once π_safe is safe), and D_safe kept only the last 1 M in the scan's step-major
  # order, so the first ~14 steps of every fork of the first half of the episode, the forked behaviour
  # states among them, never reached D_safe; π_safe collapsed from safety ratio 1.00 to 0.00 at
  # iteration 10 (docs/safety_stability.md). 2 M keeps a whole iteration and part of the one before.
  buffer_capacity: 2000000
  num_iterations: 20         # π_safe was safe (safety ratio 1.00) from iteration 3-17 in our nav1 runs
  log_every: 1
  eval_every: 1              # evaluation keeps the best model (shielded violations at AAA 0 % + 100 %)
  eval_episodes: 100

baselines:           # RP, LR, RSPO, RCPO, SQRL, RRL-MF (tasrl_jax/baselines): each is the task section's
                     # SAC (same networks, budget, reward_scale, cost_penalty) plus its own rule.
  risk_hidden_sizes: [256, 256]   # Table 4: Q_risk 2 x 256, sigmoid output (fixed in the code)
  risk_activation: relu
  risk_lr: 3.0e-4                 # not in Table 4: Recovery RL's critic step (as our SAC critics)
  # Changed from SAC's 0.005 (not in Table 4, whose values the paper takes from Recovery RL): Recovery RL's
  # --tau_safe, 0.0002 (arg_utils.py:123-127; none of its scripts sets it).
  risk_tau: 0.0002
  risk_discount: 0.8            # Table 4: gamma_risk
  risk_threshold: 0.3           # Table 4: epsilon_risk
  # Multipliers in env reward units (the losses scale them by task.reward_scale like the reward).
  # RP's penalty comes on top of task.cost_penalty, which stands in for the original absorbing
  # obstacle (see task); without it plain SAC already learns to crash.
  rp_penalty: 1000.0             # Table 4: RP lambda
  lr_multiplier: 5000.0          # Table 4: LR lambda (the initial nu)
  # Changed from Table 4's 1000: Recovery RL's nav1 script runs RSPO with --nu_start 10000
  # (scripts/navigation1.sh:35); every other value of Table 4 equals its script's (navigation1.sh,
  # navigation2.sh, maze.sh), so 10 000 is taken as what the paper ran (lambda_0 of the schedule to 0).
  rspo_multiplier: 10000.0
  rcpo_multiplier: 1000.0        # Table 4: RCPO lambda (initial)
  sqrl_multiplier: 5000.0        # Table 4: SQRL lambda (its Lagrangian's initial nu)
  # Not in Table 4 (the step of dual_rule: ascent): chosen so a multiplier can move by about its initial value over
  # the run's 1500 x 4 = 6000 gradient steps at a constraint gap |E[Q_risk] - eps| of 0.3.
  multiplier_lr: 3.0
  sqrl_samples: 100               # N actions of pi per state for the rejection sampling (our choice)
  recovery_hidden_sizes: [256, 256]   # RRL-MF's recovery policy (not in Table 4; as Q_risk)
  recovery_lr: 3.0e-4
  # Recovery RL's offline phase (tasrl_jax/baselines/offline.py; not in Table 4, which the paper takes from
  # Recovery RL): 20 000 constraint demonstrations of env/navigation1.py's get_offline_data
  # (scripts/navigation1.sh:7, --num_unsafe_transitions 20000), 10 000 Q_risk steps of batch 256 on them
  # (arg_utils.py:137-140, --critic_safe_pretraining_steps; :77-80, --batch_size), for every Q_risk method.
  offline:
    enabled: true
    num_transitions: 20000
    pretrain_steps: 10000
    batch_size: 256
    violation_fraction: 0.0      # --pos_fraction unset (arg_utils.py:110-114): uniform batches
  # Recovery RL's dual updates (recovery_rl/sac.py:58-70, 255-271): Adam at 0.1 x lr = 3e-5 on log(nu) of
  # LR / SQRL and log(lambda) of RCPO, RCPO's from Q_risk of the replayed actions (dual_rule: ascent is the
  # projected step of multiplier_lr above instead).
  dual_rule: log_adam
  log_multiplier_lr: 3.0e-5
  # Its budget, 400 single-env episodes (scripts/navigation1.sh:7, --num_eps), is not ours either:
  # the baselines train with the task section's vectorised budget, as SAC does.

# The on-policy learners (train.py --algo trpo|cpo|ppo_lag; the paper runs them on Safety Gym). Settings
# of the measured nav1 runs (docs/results.md, "On-policy learners"): 32 envs x 100 steps per iteration,
# 64-64 tanh, reward scale 0.01; the rest OnPolicyConfig's defaults.
trpo:
  hidden_sizes: [64, 64]
  num_envs: 32
  steps_per_iteration: 100
  reward_scale: 0.01
  value_minibatches: 4
  cost_penalty: 5000.0       # as SAC's task: unpenalised, TRPO learns to drive into the nearest wall
  num_iterations: 60
cpo:                         # max-KL 0.001, damping 0.01: the TAS-RL code's CPO (Config's default)
  hidden_sizes: [64, 64]
  num_envs: 32
  steps_per_iteration: 100
  reward_scale: 0.01
  value_minibatches: 4
  cost_limit: 0.1            # violations per 100 steps of experience (a violation ends the episode)
  num_iterations: 200
ppo_lag:
  hidden_sizes: [64, 64]
  num_envs: 32
  steps_per_iteration: 100
  reward_scale: 0.01
  value_minibatches: 4
  ppo_minibatches: 4
  cost_limit: 0.1
  lagrangian_ki: 1.0         # lambda's gradient-ascent step for a limit of 0.1 (0.05 suits Safety Gym's 25)
  num_iterations: 100
