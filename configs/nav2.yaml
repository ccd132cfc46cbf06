# Navigation 2 (the paper's App. D.1, docs/envs.md): one obstacle across the straight way to the goal.
# One section per learner; shared keys at the top.
# Defaults are the paper's Table 3 and the public configs; every change from them says why. Measurements behind the
# choices: docs/results.md ("Why the configs differ from the paper").
env: nav2
num_envs: 128        # parallel envs per seed, sized for a 2-core CPU (train.py --num-envs 256 works too)
seed: 0
num_seeds: 1         # train.py --seeds 4 trains four seeds at once (vmap)

task:                # π_task: SAC on the env reward
  objective: reward
  # Added: 2 seeds in one vmap, the one with the higher deterministic success is π_task
  # (SACConfig.candidates): 1 of 3 GPU seeds ended at 0 % success, 94 % violations (docs/results.md).
  candidates: 2
  # Changed from the public config's 512: measured on this CPU budget, 512 wide reached the goal on 1 of 2 seeds
  # in 1000 iterations (235 s), 128 wide on 2 of 2 by iteration 500 (60 s for both). With raw inputs
  # of ~50 a wider layer takes larger steps in function space for the same Adam lr. On a GPU with a
  # larger budget try --set task.hidden_sizes=[512,512].
  hidden_sizes: [128, 128]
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
  buffer_capacity: 200000    # every transition of the run (129k) fits
  num_iterations: 1000       # 129k env steps, 4000 updates
  warmup_iterations: 10      # 1280 uniform random steps before the first update
  log_every: 100
  checkpoint_every: 500
  eval_every: 500
  eval_episodes: 100

adversary:           # π_adv, Q_adv: SAC on the cost C (1 on a violation)
  objective: cost
  # Added: 4 seeds in one vmap, the one with the most violations is π_adv (SACConfig.candidates).
  # SAC on the sparse cost is seed-fragile: 2 of 3 GPU seeds and 1 of 3 CPU seeds collapsed or never found the obstacle (docs/results.md).
  candidates: 4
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
  updates_per_iteration: 4   # changed from 2 with tau, as nav1: twice the critic steps for the same env steps
  # Changed from the public config's 0.99 to Table 4's gamma_risk for nav2 (as the maze's 0.5): at 0.99 Q_adv
  # stayed high along π_task's whole way round the obstacle (T_shield 0.71-0.93), and the shield turned
  # π_task back: shielded success 0.00 in 8 of the 9 pipeline runs recorded (0.58 in the other); in
  # two threshold sweeps no threshold was both safe and unblocked. At 0.65 Q_adv falls off within a few steps of
  # the obstacle: T_shield 0.31-0.48 (the paper's 0.5), shielded success 1.00 with 0 / 0 violations
  # on seeds 0-2, and π_adv still crashes the unshielded π_task in 100 of 100 episodes at AAA 100 %
  # (docs/results.md).
  discount: 0.65
  # Changed, as configs/nav1.yaml explains: tau 0.05 and an entropy-free target, so Q_adv is pi_adv's
  # discounted violation probability. On nav2 that alone was not enough: a violation happens once per
  # 20-step path to the obstacle, uniform replay rarely shows it, and Q_adv stayed at -1.0 ... 0.09
  # along violating paths whose last target is 1. Three more changes (run "G", seed 0, CPU;
  # docs/results.md): a quarter of each batch from the episode-ending transitions (terminal replay),
  # TD targets clipped into [0, 1] (without it Q_adv read 1.15-1.26 at the start), and exploring
  # starts. Q_adv then reads 0.97-1.01 for the step into the obstacle and T_shield is 0.84.
  tau: 0.05
  entropy_backup: false
  terminal_fraction: 0.25
  terminal_capacity: 10000
  q_target_bounds: [0.0, 1.0]
  exploring_starts: 0.5
  buffer_capacity: 200000
  # The obstacle is 20 units from the start and C is 0 until the agent first reaches it, so the
  # adversary explores blind (uniform random actions only rarely get there). With 600 iterations one
  # of two seeds found it by iteration ~300 and one only by ~550, too late to converge: 1000 here.
  num_iterations: 1000       # 129k env steps, 2000 updates
  warmup_iterations: 10
  log_every: 50
  checkpoint_every: 500
  eval_every: 500
  eval_episodes: 100

safety:              # π_safe, Q_est, VAE: TAS-RL's Algorithm 1 (Table 3)
  hidden_sizes: [512, 512]   # Table 3
  activation: relu
  lr: 3.0e-4                 # Table 3
  beta: 0.7                  # Table 3
  eta: 0.5                   # Table 3
  vae_hidden_sizes: [256, 256]  # not in Table 3; the public code's VAE is small
  vae_lr: 1.0e-3
  vae_beta_kl: 0.0           # Algorithm 1's VAE: 0 reproduces the public code (a deterministic auto-encoder)
  critic_lr: 3.0e-4
  lookahead: 2               # m, Algorithm 1's look-ahead
  # Changed from Algorithm 1's Q_est (regression actions a ~ π_safe only, look-ahead from the stored s',
  # unclipped samples) to nav1's three settings. With Algorithm 1, seed 0 of a 3-seed CPU run fell from
  # safety ratio 1.00 to 0.00-0.98 at iterations 3-17: at the start states Q_est rated +x (toward the
  # obstacle) least risky while Q_adv, which its target holds for the action taken, rated -x, -y, and
  # π_safe's mean followed Q_est. The uniform rows alone kept seed 0 at 1.00 to iteration 22 but not at
  # 23, and seed 2 fell at 9 and 11, where Q_adv is nearly flat at the start. With all three, every
  # evaluation of the same task, adversary and threshold read 1.00 alone and 0 shielded violations at
  # AAA 0 % in 40 iterations on all three seeds; on a second set (seeds 3-5) π_safe alone read 1.00 from
  # iteration 3 to 40 on every seed (docs/safety_stability.md, "nav2: where π_safe heads").
  lookahead_from: model
  clip_samples: true
  critic_uniform_actions: 0.5
  fork_every: 1              # fork at every behaviour step, as the paper
  # Changed from batch 64 and 2 updates per behaviour episode (public code): one iteration forks
  # num_envs x 100 states and writes up to ~1.3 M transitions, so 64 updates of 256 per iteration.
  batch_size: 256
  updates_per_iteration: 64
  buffer_capacity: 1000000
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
  risk_discount: 0.65            # Table 4: gamma_risk
  risk_threshold: 0.2           # Table 4: epsilon_risk
  # Multipliers in env reward units (the losses scale them by task.reward_scale like the reward).
  # RP's penalty comes on top of task.cost_penalty, which stands in for the original absorbing
  # obstacle (see task); without it plain SAC already learns to crash.
  rp_penalty: 3000.0             # Table 4: RP lambda
  lr_multiplier: 1000.0          # Table 4: LR lambda (the initial nu)
  rspo_multiplier: 2000.0        # Table 4: RSPO lambda (lambda_0 of the schedule decaying to 0)
  rcpo_multiplier: 5000.0        # Table 4: RCPO lambda (initial)
  sqrl_multiplier: 1000.0        # Table 4: SQRL lambda (its Lagrangian's initial nu)
  # Not in Table 4 (the step of dual_rule: ascent): chosen so a multiplier can move by about its initial value over
  # the run's 1000 x 4 = 4000 gradient steps at a constraint gap |E[Q_risk] - eps| of 0.3.
  multiplier_lr: 2.0
  sqrl_samples: 100               # N actions of pi per state for the rejection sampling (our choice)
  recovery_hidden_sizes: [256, 256]   # RRL-MF's recovery policy (not in Table 4; as Q_risk)
  recovery_lr: 3.0e-4
  # Recovery RL's offline phase (tasrl_jax/baselines/offline.py; not in Table 4, which the paper takes from
  # Recovery RL): 20 000 constraint demonstrations of env/navigation2.py's get_offline_data
  # (scripts/navigation2.sh:7, --num_unsafe_transitions 20000), 10 000 Q_risk steps of batch 256 on them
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
  # Its budget, 400 single-env episodes (scripts/navigation2.sh:7, --num_eps), is not ours either:
  # the baselines train with the task section's vectorised budget, as SAC does.
