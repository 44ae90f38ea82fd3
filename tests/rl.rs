//! Behaviour of the RL stack at its public boundary: the MDP's episode rules, parallel stepping,
//! the Double-DQN target, a short training that beats random, determinism (same seed → identical
//! curve, weights and evaluation) and exact `--resume`.

use std::path::Path;
use std::sync::Arc;
use usview::anatomy::Priors;
use usview::mdp::{phantom_volumes, BlindSpot, EnvVolume};
use usview::mdp::{EnvConfig, EpisodeMode, InitMode, ProbeEnv, VecEnv};
use usview::rl::{self, double_dqn_target, EvalSet, EvalSummary, RandomPolicy, RlConfig, StandardViews, TrainOptions};
use usview::sim::{Action, HOLD};
use usview::util;
use usview::volume::phantom::PhantomConfig;
use usview::volume::reference::ReferenceConfig;

fn volumes(seeds: &[u64]) -> Arc<[EnvVolume]> {
    phantom_volumes(seeds, &PhantomConfig::default(), &ReferenceConfig::default())
        .expect("phantoms")
        .into()
}

fn priors_for(seeds: &[u64], image_size: usize) -> Priors {
    let opts = StandardViews {
        image_size,
        ..Default::default()
    };
    rl::priors_from_phantoms(seeds, &PhantomConfig::default(), &ReferenceConfig::default(), &opts)
        .expect("priors")
        .0
}

/// A tiny configuration: one training phantom, 64x64 slices, a small network.
fn tiny_config(total_steps: usize) -> RlConfig {
    let mut c = RlConfig {
        seed: 7,
        train_seeds: "1".into(),
        val_seeds: "1".into(),
        ..Default::default()
    };
    c.env.image_size = 64;
    c.network.hidden = vec![64, 64];
    c.dqn.learning_starts = 1_000;
    c.dqn.replay_capacity = 50_000;
    c.dqn.batch_size = 64;
    c.dqn.eps_decay_steps = total_steps / 2;
    c.dqn.target_update_every = 250;
    c.dqn.lr = 1e-3;
    c.train.total_steps = total_steps;
    c.train.num_envs = 8;
    c.train.eval_every = total_steps / 2;
    c.train.eval_episodes = 20;
    c.train.checkpoint_every = total_steps;
    c.train.log_step_every = 10;
    c
}

fn opts(out: &Path) -> TrainOptions {
    TrainOptions {
        out: out.to_path_buf(),
        resume: false,
        threads: 1,
        progress: false,
        stop_after: None,
    }
}

#[test]
fn episodes_truncate_at_t_and_stop_after_k_holds_only_when_acquiring() {
    let vols = volumes(&[1]);
    let cfg = EnvConfig {
        image_size: 64,
        horizon: 10,
        ..Default::default()
    };
    let priors = Arc::new(priors_for(&[1], 64));
    for mode in [EpisodeMode::Train, EpisodeMode::Acquire] {
        let mut env = ProbeEnv::new(
            vols.clone(),
            priors.clone(),
            &cfg,
            mode,
            InitMode::Apex,
            util::rng(3, 0),
        )
        .unwrap();
        let s0 = env.reset().unwrap();
        // hold keeps the view: same state, same reward
        let r = env.step(HOLD);
        assert_eq!(r.next_state, s0);
        let r2 = env.step(HOLD);
        assert_eq!(r2.reward, r.reward);
        assert!(!r2.done());
        let r3 = env.step(HOLD);
        assert_eq!(
            r3.terminated,
            mode == EpisodeMode::Acquire,
            "K = 3 holds stop only an acquisition"
        );
        assert!(!r3.truncated);
        if mode == EpisodeMode::Train {
            let mut last = r3;
            for _ in 3..10 {
                last = env.step(Action(0));
            }
            assert!(last.truncated && !last.terminated, "T = 10 truncates (bootstrapped)");
            assert_eq!(env.steps(), 10);
        }
    }
}

#[test]
fn the_blind_spot_hides_small_chambers_from_the_state_but_not_from_the_reward() {
    let vols = volumes(&[1]);
    let cfg = EnvConfig {
        image_size: 64,
        ..Default::default()
    };
    let priors = Arc::new(priors_for(&[1], 64));
    let make = |blind: Option<BlindSpot>| {
        ProbeEnv::new(
            vols.clone(),
            priors.clone(),
            &cfg,
            EpisodeMode::Train,
            InitMode::Apex,
            util::rng(3, 0),
        )
        .unwrap()
        .with_blind_spot(blind)
    };
    let (mut plain, mut none, mut all) = (
        make(None),
        make(Some(BlindSpot {
            min_px: 0.0,
            max_px: 0.0,
        })),
        // larger than any chamber of a 256 x 256 view: nothing is perceived
        make(Some(BlindSpot {
            min_px: 1e9,
            max_px: 1e9,
        })),
    );
    let (mut hidden, mut differ) = (0, 0);
    for _ in 0..20 {
        let s0 = plain.reset().unwrap();
        assert_eq!(none.reset().unwrap(), s0, "a zero blind spot changes nothing");
        let s_all = all.reset().unwrap();
        assert_eq!(all.features(), plain.features(), "the true view is the same");
        assert_eq!(all.pose(), plain.pose());
        hidden += s_all.iter().take(6).all(|&v| v == 0.0) as usize;
        for a in [Action(0), Action(2), Action(4), HOLD] {
            let (p, n, b) = (plain.step(a), none.step(a), all.step(a));
            assert_eq!(p, n);
            assert_eq!(p.reward, b.reward, "the reward is that of the true view");
            differ += (p.next_state != b.next_state) as usize;
        }
    }
    assert_eq!(hidden, 20, "every state without chambers");
    assert!(differ > 0);
}

#[test]
fn parallel_and_sequential_stepping_agree() {
    let vols = volumes(&[2]);
    let cfg = EnvConfig {
        image_size: 64,
        horizon: 15,
        ..Default::default()
    };
    let priors = Arc::new(priors_for(&[2], 64));
    let make = |threads| {
        let envs = (0..6)
            .map(|i| {
                ProbeEnv::new(
                    vols.clone(),
                    priors.clone(),
                    &cfg,
                    EpisodeMode::Train,
                    InitMode::PhantomLike,
                    util::rng(5, i),
                )
                .unwrap()
            })
            .collect();
        VecEnv::new(envs, threads).unwrap()
    };
    let (mut a, mut b) = (make(1), make(2));
    assert_eq!(a.reset().unwrap(), b.reset().unwrap());
    let mut rng = util::rng(9, 0);
    for _ in 0..40 {
        let actions: Vec<Action> = (0..6)
            .map(|_| Action(rand::RngExt::random_range(&mut rng, 0..7u8)))
            .collect();
        let (ra, rb) = (a.step(&actions).unwrap(), b.step(&actions).unwrap());
        for ((sa, ea), (sb, eb)) in ra.iter().zip(&rb) {
            assert_eq!(sa, sb);
            assert_eq!(
                ea.map(|e| (e.steps, e.success, e.next_initial)),
                eb.map(|e| (e.steps, e.success, e.next_initial))
            );
        }
    }
}

#[test]
fn double_dqn_target_unit() {
    use tch::Tensor;
    let q_online = Tensor::from_slice(&[1.0f32, 2.0, 0.0, 5.0, -1.0, 4.0]).view([2, 3]);
    let q_target = Tensor::from_slice(&[7.0f32, 3.0, 9.0, 2.0, 8.0, 6.0]).view([2, 3]);
    let reward = Tensor::from_slice(&[0.5f32, 1.0]);
    let terminated = Tensor::from_slice(&[0.0f32, 1.0]);
    let gamma = Tensor::from_slice(&[0.5f32, 0.5]);
    let y: Vec<f32> = Vec::try_from(&double_dqn_target(&q_online, &q_target, &reward, &terminated, &gamma)).unwrap();
    // row 0: online argmax = 1 -> target 3.0 (not the target's own max 9.0): 0.5 + 0.5 * 3
    // row 1: terminal: reward only
    assert_eq!(y, vec![2.0, 1.0]);
}

#[test]
fn short_training_beats_random() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(24_000);
    let priors = priors_for(&[1], 64);
    let s = rl::train(&cfg, &priors, &opts(dir.path())).unwrap();
    assert_eq!(s.steps, 24_000);
    assert!(dir.path().join("train.mcap").is_file() && dir.path().join("curves.png").is_file());
    let (agent, acfg) = rl::load_agent(dir.path()).unwrap();
    // held-out starts (another seed than validation) on the training anatomy
    let mut set = EvalSet::new(
        volumes(&[1]),
        Arc::new(acfg.priors.clone()),
        &acfg.env,
        InitMode::Apex,
        60,
        12345,
    )
    .unwrap();
    let dqn = EvalSummary::of(&set.run(&mut rl::DqnPolicy::new(&agent)).unwrap());
    let random = EvalSummary::of(&set.run(&mut RandomPolicy::new(util::rng(1, 2))).unwrap());
    eprintln!(
        "dqn {:.3} / {:.1} steps, random {:.3} / {:.1} steps",
        dqn.success_rate, dqn.mean_steps, random.success_rate, random.mean_steps
    );
    assert!(
        dqn.success_rate > random.success_rate + 0.1,
        "dqn {dqn:?}\nrandom {random:?}"
    );
    assert!(dqn.mean_return > random.mean_return);
}

#[test]
fn same_seed_gives_identical_curve_weights_and_eval_and_resume_is_exact() {
    let mut cfg = tiny_config(4_000);
    cfg.network.history = 1; // the observation history travels in the checkpoint too
                             // so do the blind spot's per-episode thresholds and the training-only starts
    cfg.train.blind_spot = Some(BlindSpot {
        min_px: 100.0,
        max_px: 2000.0,
    });
    cfg.train.start_min_visible = Some(1);
    let priors = priors_for(&[1], 64);
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    rl::train(&cfg, &priors, &opts(a.path())).unwrap();
    rl::train(&cfg, &priors, &opts(b.path())).unwrap();
    // c: stopped after 2,000 transitions, then resumed
    let first = rl::train(
        &cfg,
        &priors,
        &TrainOptions {
            stop_after: Some(2_000),
            ..opts(c.path())
        },
    )
    .unwrap();
    assert_eq!(first.steps, 2_000);
    let resumed = rl::train(
        &cfg,
        &priors,
        &TrainOptions {
            resume: true,
            ..opts(c.path())
        },
    )
    .unwrap();
    assert_eq!((resumed.resumed_from, resumed.steps), (Some(2_000), 4_000));
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    for f in ["curve.json", "last.safetensors", "best.safetensors"] {
        assert!(
            read(a.path(), f) == read(b.path(), f),
            "{f} differs between two runs with the same seed"
        );
        assert!(
            read(a.path(), f) == read(c.path(), f),
            "{f} differs after stop + --resume"
        );
    }
    let eval = |d: &Path| {
        let (agent, acfg) = rl::load_agent(d).unwrap();
        let mut set = EvalSet::new(
            volumes(&[1]),
            Arc::new(acfg.priors.clone()),
            &acfg.env,
            InitMode::PhantomLike,
            20,
            3,
        )
        .unwrap();
        serde_json::to_string(&EvalSummary::of(&set.run(&mut rl::DqnPolicy::new(&agent)).unwrap())).unwrap()
    };
    assert_eq!(eval(a.path()), eval(b.path()));
    // a different seed gives a different curve
    let d = tempfile::tempdir().unwrap();
    rl::train(&RlConfig { seed: 8, ..cfg.clone() }, &priors, &opts(d.path())).unwrap();
    assert!(read(a.path(), "curve.json") != read(d.path(), "curve.json"));
}

#[test]
fn start_filter_widens_and_stratifies_the_initial_views() {
    use usview::anatomy::DeviationLevel;
    use usview::rl::StartFilter;
    let vols = volumes(&[1]);
    let priors = Arc::new(priors_for(&[1], 64));
    let env = EnvConfig {
        image_size: 64,
        ..EnvConfig::default()
    };
    let plain = EvalSet::new(vols.clone(), priors.clone(), &env, InitMode::Apex, 12, 3).unwrap();
    let same = EvalSet::with_starts(
        vols.clone(),
        priors.clone(),
        &env,
        InitMode::Apex,
        12,
        3,
        &StartFilter::default(),
    )
    .unwrap();
    assert_eq!(
        plain.initials, same.initials,
        "the default filter draws exactly what new() draws"
    );
    for level in [DeviationLevel::Moderate, DeviationLevel::Severe] {
        let filter = StartFilter {
            max_deg: Some(60.0),
            level: Some(level),
            ..Default::default()
        };
        let mut set = EvalSet::with_starts(vols.clone(), priors.clone(), &env, InitMode::Apex, 6, 3, &filter).unwrap();
        for init in set.initials.clone() {
            set.env.reset_to(init);
            assert_eq!(set.env.initial_level(), level);
        }
    }
    // a range too narrow for any severe view: a clear error, not a hang
    let narrow = StartFilter {
        max_deg: Some(2.0),
        level: Some(DeviationLevel::Severe),
        ..Default::default()
    };
    let err = EvalSet::with_starts(vols, priors, &env, InitMode::Apex, 1, 3, &narrow)
        .err()
        .unwrap();
    assert!(err.to_string().contains("no severe initial view"), "{err}");
}

#[test]
fn paper_start_mix_gives_the_papers_level_counts() {
    use usview::anatomy::DeviationLevel::{self, Mild, Moderate, Severe};
    use usview::rl::{stratified_levels, StartFilter, StartMix, PAPER_TRIAL_LEVELS};
    let count = |v: &[DeviationLevel], l: DeviationLevel| v.iter().filter(|&&x| x == l).count();
    // 15 episodes: exactly the paper's 2 mild, 7 moderate, 6 severe, interleaved
    let l15 = stratified_levels(15, &PAPER_TRIAL_LEVELS);
    assert_eq!(
        [count(&l15, Mild), count(&l15, Moderate), count(&l15, Severe)],
        [2, 7, 6]
    );
    assert_ne!(&l15[..2], &[Mild, Mild], "levels are interleaved, not in blocks");
    // other counts in proportion (largest remainder), every prefix close to the proportions
    for (n, want) in [
        (30, [4, 14, 12]),
        (1, [0, 1, 0]),
        (7, [1, 3, 3]),
        (105, [14, 49, 42]),
        (16, [2, 8, 6]),
    ] {
        let l = stratified_levels(n, &PAPER_TRIAL_LEVELS);
        assert_eq!(l.len(), n);
        assert_eq!(
            [count(&l, Mild), count(&l, Moderate), count(&l, Severe)],
            want,
            "n = {n}"
        );
        for k in 1..=n {
            let prefix = &l[..k];
            for (level, w) in PAPER_TRIAL_LEVELS {
                let share = w as f64 / 15.0 * k as f64;
                assert!(
                    (count(prefix, level) as f64 - share).abs() < 1.5,
                    "n = {n}, prefix {k}: {level} {} vs {share:.2}",
                    count(prefix, level)
                );
            }
        }
    }
    assert!(stratified_levels(0, &PAPER_TRIAL_LEVELS).is_empty());

    // drawn starts have the planned levels; --start-level overrides the mix
    let vols = volumes(&[1, 2]);
    let priors = Arc::new(priors_for(&[1, 2], 64));
    let env = EnvConfig {
        image_size: 64,
        ..EnvConfig::default()
    };
    let paper = StartFilter {
        mix: StartMix::Paper,
        ..Default::default()
    };
    let mut set =
        EvalSet::with_starts(vols.clone(), priors.clone(), &env, InitMode::PhantomLike, 15, 4, &paper).unwrap();
    let mut levels = Vec::new();
    for init in set.initials.clone() {
        set.env.reset_to(init);
        levels.push(set.env.initial_level());
    }
    assert_eq!(levels, l15);
    let only = StartFilter {
        level: Some(Mild),
        mix: StartMix::Paper,
        ..Default::default()
    };
    assert_eq!(only.levels(3), vec![Some(Mild); 3]);
    assert_eq!(StartFilter::default().levels(2), vec![None, None]);
    // an explicit range too narrow for a severe start is an error naming the level, not a hang
    let narrow = StartFilter {
        max_deg: Some(2.0),
        mix: StartMix::Paper,
        ..Default::default()
    };
    let err = EvalSet::with_starts(vols, priors, &env, InitMode::Apex, 3, 4, &narrow)
        .err()
        .unwrap();
    assert!(err.to_string().contains("initial view in"), "{err}");
}
