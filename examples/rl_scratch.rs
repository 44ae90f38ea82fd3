//! scratch: timing of the DQN update (to be removed)
use usview::rl::*;
fn main() -> anyhow::Result<()> {
    tch::set_num_threads(1);
    let cfg = RlConfig::default();
    for (hidden, dueling, hist) in [(vec![128i64, 128], false, 0usize), (vec![128, 128], true, 2), (vec![256, 256], true, 2)] {
        let net = QNetConfig { hidden: hidden.clone(), history: hist, dueling };
        let dim = obs_dim(hist);
        let mut dq = cfg.dqn.clone();
        dq.target_tau = 0.005;
        let mut l = DqnLearner::new(QAgent::new(dim, &net), QAgent::new(dim, &net), &dq)?;
        let mut rb = ReplayBuffer::new(10000, dim);
        let mut rng = usview::util::rng(0, 0);
        for k in 0..10000 { let o: Vec<f32> = (0..dim).map(|j| ((k * 7 + j) % 13) as f32 / 13.0).collect(); rb.push(&o, k % 7, 0.1, &o, false, 0.9); }
        let mut b = Batch::default();
        for _ in 0..50 { rb.sample_into(128, &mut rng, &mut b); l.update(&b)?; }
        let t = std::time::Instant::now();
        let n = 500;
        let mut ts = 0.0;
        for _ in 0..n { let t1 = std::time::Instant::now(); rb.sample_into(128, &mut rng, &mut b); ts += t1.elapsed().as_secs_f64(); l.update(&b)?; }
        let dt = t.elapsed().as_secs_f64() / n as f64;
        let obs = vec![0.1f32; 16 * dim];
        let t2 = std::time::Instant::now();
        for _ in 0..n { l.online.q_values(&obs)?; }
        let df = t2.elapsed().as_secs_f64() / n as f64;
        eprintln!("{hidden:?} dueling {dueling} hist {hist}: update {:.3} ms (sampling {:.3} ms), forward16 {:.3} ms", dt * 1e3, ts / n as f64 * 1e3, df * 1e3);
    }
    Ok(())
}
