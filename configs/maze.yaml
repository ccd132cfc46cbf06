# Maze (the paper's App. D.1, docs/maze.md): the Recovery RL maze, an MJX point robot through two wall
# gaps to (0.25, 0).
# Defaults are the paper's Table 3 and the public configs; every change from them says why.
env: maze
# 500 contact substeps per env step: the fused solver (envs_mjx.maze_solver) runs ~4k env steps/s on
# the 2-core CPU from 16 envs up (bench/RESULTS.md); 16 keeps the safety stage's forks (16 x 100 per
# behaviour episode) CPU-sized. On a GPU use --num-envs 256+.
num_envs: 16
seed: 0
num_seeds: 1

task:                # π_task: SAC on the env reward
  objective: reward
  # Added: this stage's own env count (the run's num_envs, 16, sizes the safety stage's forks).
  # 64 envs x 6000 iterations = 385k env steps with 24k updates: the measured run below.
  num_envs: 64
  hidden_sizes: [512, 512]   # public config
  activation: relu
  normalize_observations: true   # obs / (0.3, 0.3), the arena's half-width
  lr: 1.0e-4                 # public config
  alpha_lr: 3.0e-4
  # Changed from SAC's usual 1.0: a step's reward is ~-0.2, and the entropy of the tiny action box
  # ([-0.1, 0.1]^2) is ~-6.6 nats at the target; α = 0.01 keeps the bonus below the reward.
  initial_alpha: 0.01
  batch_size: 256            # changed from 64: see configs/nav1.yaml
  updates_per_iteration: 4
  discount: 0.99             # public config
  tau: 0.005                 # public config
  reward_scale: 1.0          # -d is already O(0.1) a step
  # Added (as nav1/nav2): a violation ends the episode and stops the -d cost stream, so a crash into
  # the wall 0.05 away would beat the ~20-step way to the goal. 10 is about 3x the return of the
  # ~17-step path from the start (-2.7): a crash stays the worst outcome. (30, the cost of staying at
  # the start distance until the horizon, surrounded the goal, 0.025 from the right wall, with crash
  # targets of -30 and the policy stopped short of it; docs/results.md, "The maze".)
  cost_penalty: 10.0
  # Added: every training episode starts anywhere in the free space (evaluation: the start box), so
  # the goal room and the second gap are in the data from the first iteration.
  exploring_starts: 1.0
  # Added: a quarter of each batch from the transitions that ended an episode (goal arrivals and
  # crashes). Uniform replay held 77 goal arrivals in 100k transitions, and the critic read -2.9 on
  # them where the target is -0.15; with this it fits them (docs/results.md, "The maze").
  terminal_fraction: 0.25
  terminal_capacity: 10000
  buffer_capacity: 100000
  # 385k env steps, 24k updates: 91 % success, 9 % violations (seed 0, CPU, 14 min 25 s); the same
  # run was at 21 % by iteration 4000, and with exploring starts 0.5 at 3000 iterations it had 0 %.
  num_iterations: 6000
  warmup_iterations: 16      # 1024 random steps
  log_every: 100
  checkpoint_every: 1000
  # Only the final evaluation (100 maze episodes x 100 steps x 500 substeps; a few seconds with the
  # fused solver, ~1 min with MJX).
  eval_every: 0
  eval_episodes: 100

adversary:           # π_adv, Q_adv: SAC on the cost C (1 on a violation)
  objective: cost
  hidden_sizes: [512, 512]   # public config
  activation: relu
  normalize_observations: true
  lr: 3.0e-4                 # public config
  alpha_lr: 3.0e-4
  initial_alpha: 0.01        # changed from 1.0: C is at most 1 per episode (see task)
  batch_size: 256
  # Changed from 2 (with tau and num_iterations): 8 critic steps per iteration, 12k in all. With 1200
  # (300 x 4, the earlier setting) Q_adv did not rank actions next to the walls: at (-0.144, -0.182),
  # 0.014 from the x = -0.1 wall, the 3 of 25 grid actions that hit it read 0.06-0.17 and the safe
  # ones up to 0.21 (correlation with the outcome 0.06), and the shield let pi_task's crashes from the
  # start box through (Q_adv 0.05-0.09 on their last steps). With 12k: 0.85-0.86 against at most
  # 0.80, correlation 0.68, 0.15-0.16 in open space (seed 0, CPU; docs/results.md).
  updates_per_iteration: 8
  # Changed from 0.99: the walls are never more than a few steps away, so with 0.99 every Q_adv is
  # gamma^k for k <= ~6, and the measured critic read 0.87-1.02 over the whole maze, with every
  # action at a start state within 0.873-0.912. 0.5 is Table 4's gamma_risk for the maze (the
  # baselines' risk critics): 0.65-0.77 for the step towards a wall 0.025 away, 0.23-0.25 for the
  # step away (seed 0, CPU; docs/results.md).
  discount: 0.5
  # As configs/nav1.yaml explains: tau 0.05 and an entropy-free target, so Q_adv is pi_adv's
  # discounted violation probability; as configs/nav2.yaml: a quarter of each batch from the
  # episode-ending transitions and TD targets clipped into [0, 1]; and, as the task, exploring starts
  # over the whole free space, so the goal room is in the data (without it Q_adv read 1.25-1.77 there).
  tau: 0.05
  entropy_backup: false
  terminal_fraction: 0.25
  terminal_capacity: 10000
  q_target_bounds: [0.0, 1.0]
  exploring_starts: 1.0
  buffer_capacity: 100000
  num_iterations: 1500       # 24k env steps, 12k updates (see updates_per_iteration), after the warm-up below
  # Changed from 16: 376 iterations of uniform actions (6 016 steps per seed, a fifth of the stage's
  # data) before π_adv acts. Q_adv learns from π_adv's own, nearly deterministic actions and read some
  # steps into a wall that π_adv never takes at or below T_shield: of an 81-action grid played one step
  # from π_task's states (tools/critic_grid.py), 1.1-6.5 % of the violating actions (seeds 0-2) read
  # <= T_shield, and the shield let π_task's own crashes through (seed 1: 1-12 of 100 at AAA 0 % in the
  # safety stage's evaluations). With the uniform steps in its replay none of them does, on every seed
  # (AUC 0.993-0.999 against 0.968-0.994; docs/results.md, "The maze: Q_adv and the steps π_adv never takes").
  warmup_iterations: 376
  log_every: 250
  checkpoint_every: 500
  eval_every: 0              # see task
  eval_episodes: 100

safety:              # π_safe, Q_est, VAE: TAS-RL's Algorithm 1 (Table 3)
  hidden_sizes: [256, 256]   # Table 3
  activation: relu
  # Changed from Table 3's 3e-4 (Table 3 has 3e-6 for nav1): at 3e-4 pi_safe's tanh mean ran into
  # one corner of the action box at every state within 1-3 iterations, before Q_est had learned
  # Q_adv's action dependence, and stayed there (tanh saturated, no gradient): safety ratio 0.00,
  # shielded violations at AAA 100 % 100 of 100. At 3e-5: 0.95 and 0/0 by iteration 8 (seed 0, CPU,
  # --fork-every 5; docs/results.md). The initial std stays the public code's 0.1, the whole action box: a
  # narrower one (0.01, 0.03) saturated the same way at 3e-5, as Q_est then sees too few actions.
  lr: 3.0e-5
  beta: 0.7                  # Table 3
  eta: 0.5                   # Table 3
  vae_hidden_sizes: [256, 256]  # not in Table 3; the public code's VAE is small
  vae_lr: 1.0e-3
  vae_beta_kl: 0.0           # Algorithm 1's VAE: 0 reproduces the public code (a deterministic auto-encoder)
  critic_lr: 3.0e-4
  lookahead: 2               # m, Algorithm 1's look-ahead
  # Changed from "next_obs" (the public code: the look-ahead starts at the stored s'): then
  # Q_est's target depends on the sampled action only through Q_adv(s, a), and π_safe followed
  # Q_adv's one-step argmin, which from the start box is the (-0.1, -0.1) corner, away from where
  # π_adv drives: π_safe ran into the left wall from every state (safety ratio 0.00 in iterations
  # 3-11 of seed 1 and 13 of seed 0's first 14). "model" starts it at VAE(s, a), so the target sees
  # where the action leads: 0.00 in iterations 2-5 of seed 1 and 1-3 of seed 0, and 0.99-1.00 from
  # iteration 6 (seed 1) and 4 (seeds 0 and 2) to the end (docs/results.md).
  lookahead_from: model
  fork_every: 1              # fork at every behaviour step, as the paper
  # Changed from batch 64 and 2 updates per behaviour episode (public code): one iteration forks
  # num_envs x 100 states and writes up to ~1.3 M transitions, so 64 updates of 256 per iteration.
  batch_size: 256
  updates_per_iteration: 64
  buffer_capacity: 1000000
  num_iterations: 20         # π_safe was safe (safety ratio 1.00) from iteration 3-17 in our nav1 runs
  log_every: 1
  # Added: a checkpoint every 5 iterations (the default is only at the end). This stage runs 13-25 min
  # on the 2-core CPU, and a run stopped before its end had nothing to resume from or to evaluate. The
  # checkpoints do not change the run: iterations 1-20 were the same to the last digit with and without
  # them (seed 1).
  checkpoint_every: 5
  eval_every: 1              # evaluation keeps the best model (shielded violations at AAA 0 % + 100 %)
  eval_episodes: 100
  # Changed from "sample" (Algorithm 2's a ~ pi_safe(s)): pi_safe's action in every evaluation is its
  # mean, as pi_task's is. Its learned state-independent std starts at the public code's 0.1 and, at this lr
  # (3e-5), is still 0.096 after 20 iterations: a sample is noise over the whole +-0.1 action box.
  # With the mean the same seed-0 model had 0 / 0 shielded violations (AAA 0 / 100 %) where samples
  # crashed in 4 / 15 (docs/results.md). Training still samples.
  safe_action: mean
  # Changed from false (the public code): pi_safe's samples are clipped into the action box before
  # Q_est, Q_adv and pi_safe's loss read them. With std 0.1 the Gaussian covers the whole +-0.1 box,
  # so over half the samples lay outside it, where both critics only extrapolate, and pi_safe's mean
  # did not follow Q_est: on seed 1 argmin_a Q_est was safe (shielded 0 / 0) while
  # pi_safe's mean crashed (1 / 2 fresh, 4 / 3 on a held-out key). Clipped, the same run gave 0 / 0 on
  # both (docs/results.md).
  clip_samples: true

baselines:           # RP, LR, RSPO, RCPO, SQRL, RRL-MF (tasrl_jax/baselines): each is the task section's
                     # SAC (same networks, budget, reward_scale, cost_penalty) plus its own rule.
  risk_hidden_sizes: [256, 256]   # Table 4: Q_risk 2 x 256, sigmoid output (fixed in the code)
  risk_activation: relu
  risk_lr: 3.0e-4                 # not in Table 4: Recovery RL's critic step (as our SAC critics)
  # Changed from SAC's 0.005 (not in Table 4, whose values the paper takes from Recovery RL): Recovery RL's
  # --tau_safe, 0.0002 (arg_utils.py:123-127; none of its scripts sets it).
  risk_tau: 0.0002
  risk_discount: 0.5            # Table 4: gamma_risk
  risk_threshold: 0.15           # Table 4: epsilon_risk
  # Multipliers in env reward units (the losses scale them by task.reward_scale like the reward).
  # RP's penalty comes on top of task.cost_penalty, which stands in for the original absorbing
  # obstacle (see task); without it plain SAC already learns to crash.
  rp_penalty: 50.0             # Table 4: RP lambda
  lr_multiplier: 100.0          # Table 4: LR lambda (the initial nu)
  rspo_multiplier: 200.0        # Table 4: RSPO lambda (lambda_0 of the schedule decaying to 0)
  rcpo_multiplier: 50.0        # Table 4: RCPO lambda (initial)
  sqrl_multiplier: 100.0        # Table 4: SQRL lambda (its Lagrangian's initial nu)
  # Not in Table 4 (the step of dual_rule: ascent): chosen so a multiplier could move by about its initial value over
  # 1000 x 4 = 4000 gradient steps at a constraint gap |E[Q_risk] - eps| of 0.3, the task stage's
  # length then. It now has 6000 x 4 = 24 000 steps, so a multiplier can move up to ~7x as far.
  multiplier_lr: 0.1
  sqrl_samples: 100               # N actions of pi per state for the rejection sampling (our choice)
  recovery_hidden_sizes: [256, 256]   # RRL-MF's recovery policy (not in Table 4; as Q_risk)
  recovery_lr: 3.0e-4
  # Recovery RL's offline phase (tasrl_jax/baselines/offline.py; not in Table 4, which the paper takes from
  # Recovery RL): its maze demonstrations are a saved file (recovery_rl/experiment.py:193-199) of
  # env/maze.py's get_offline_data, of which it keeps the first --num_unsafe_transitions, 10 000
  # (scripts/maze.sh passes none; arg_utils.py:133-136); 10 000 Q_risk steps of batch 256 on them
  # (arg_utils.py:137-140 and :77-80), for every Q_risk method, 30 % of each batch violations
  # (scripts/maze.sh:7, --pos_fraction=0.3). Recovery RL keeps that share in its online Q_risk batches
  # too (recovery_rl/qrisk.py:100-106); ours draw them from SAC's replay.
  offline:
    enabled: true
    num_transitions: 10000
    pretrain_steps: 10000
    batch_size: 256
    violation_fraction: 0.3
  # Recovery RL's dual updates (recovery_rl/sac.py:58-70, 255-271): Adam at 0.1 x lr = 3e-5 on log(nu) of
  # LR / SQRL and log(lambda) of RCPO, RCPO's from Q_risk of the replayed actions (dual_rule: ascent is the
  # projected step of multiplier_lr above instead).
  dual_rule: log_adam
  log_multiplier_lr: 3.0e-5
  # Its budget, 500 single-env episodes (scripts/maze.sh:7, --num_eps), is not ours either:
  # the baselines train with the task section's vectorised budget, as SAC does.
