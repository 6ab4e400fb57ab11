//! The event model (after ESIM / v2e): per-pixel log intensity compared with a reference
//! level; each crossing of the pixel's contrast threshold C+ / C- emits an event at the
//! linearly interpolated crossing time; a refractory period, shot noise and leak events.
//! Deterministic for a seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use evrecon_core::events::EventBatch;

/// Sensor parameters of the event model.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EventModel {
    /// Mean ON threshold (log units).
    pub c_pos: f64,
    /// Mean OFF threshold (log units).
    pub c_neg: f64,
    /// Per-pixel standard deviation of the thresholds.
    pub c_sigma: f64,
    /// Refractory period (microseconds).
    pub refractory_us: i64,
    /// Shot-noise events per pixel per second.
    pub shot_noise_hz: f64,
    /// Leak (spurious ON) events per pixel per second.
    pub leak_hz: f64,
    /// Offset inside the log: `L = ln(I + eps)`.
    pub log_eps: f64,
}

impl Default for EventModel {
    fn default() -> Self {
        EventModel { c_pos: 0.2, c_neg: 0.2, c_sigma: 0.02, refractory_us: 100, shot_noise_hz: 0.05, leak_hz: 0.02, log_eps: 0.01 }
    }
}

/// The state of every pixel.
pub struct EventSimulator {
    model: EventModel,
    width: usize,
    reference: Vec<f64>,
    c_pos: Vec<f64>,
    c_neg: Vec<f64>,
    last_event: Vec<i64>,
    last_log: Vec<f64>,
    last_t: i64,
    rng: ChaCha8Rng,
}

impl EventSimulator {
    /// Starts from the log intensities of the first render at `t_us`.
    pub fn new(model: EventModel, width: usize, first_log: Vec<f64>, t_us: i64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0e5e_0e5e);
        let n = first_log.len();
        let spread = |mean: f64, rng: &mut ChaCha8Rng| -> Vec<f64> {
            if model.c_sigma > 0.0 {
                let d = Normal::new(mean, model.c_sigma).expect("finite sigma");
                (0..n).map(|_| d.sample(rng).max(0.01)).collect()
            } else {
                vec![mean; n]
            }
        };
        let c_pos = spread(model.c_pos, &mut rng);
        let c_neg = spread(model.c_neg, &mut rng);
        EventSimulator { model, width, reference: first_log.clone(), c_pos, c_neg, last_event: vec![i64::MIN / 2; n], last_log: first_log, last_t: t_us, rng }
    }

    /// The log intensity the model uses for an intensity in [0, 1].
    pub fn log_intensity(model: &EventModel, intensity: f32) -> f64 {
        (intensity as f64 + model.log_eps).ln()
    }

    /// The `quantile` (e.g. 0.99) of |change of log intensity| from the previous render to
    /// `next_log`, as a fraction of the smallest mean threshold: the renderer's step control.
    /// A quantile rather than the maximum, because point-sampled texture edges jump however
    /// small the step; their events are spread over the step by the linear interpolation.
    pub fn step_fraction(&self, next_log: &[f64], quantile: f64) -> f64 {
        let c = self.model.c_pos.min(self.model.c_neg);
        let mut d: Vec<f64> = next_log.iter().zip(&self.last_log).map(|(a, b)| (a - b).abs()).collect();
        if d.is_empty() {
            return 0.0;
        }
        let k = ((d.len() - 1) as f64 * quantile.clamp(0.0, 1.0)).round() as usize;
        let (_, v, _) = d.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
        *v / c
    }

    /// Emits the events between the previous render and this one at `t_us`, sorted by
    /// (t, y, x).
    pub fn advance(&mut self, next_log: &[f64], t_us: i64) -> EventBatch {
        let t0 = self.last_t;
        let dt = (t_us - t0) as f64;
        let mut ev: Vec<(i64, u16, u16, u8)> = Vec::new();
        for (i, &l1) in next_log.iter().enumerate() {
            let l0 = self.last_log[i];
            let (x, y) = ((i % self.width) as u16, (i / self.width) as u16);
            let delta = l1 - l0;
            if delta != 0.0 {
                loop {
                    let (target, pol) =
                        if l1 > self.reference[i] { (self.reference[i] + self.c_pos[i], 1u8) } else { (self.reference[i] - self.c_neg[i], 0u8) };
                    let crossed = if pol == 1 { l1 >= target } else { l1 <= target };
                    if !crossed {
                        break;
                    }
                    // The crossing time, linear in log intensity between the two renders.
                    let f = ((target - l0) / delta).clamp(0.0, 1.0);
                    let t = t0 + (f * dt).round() as i64;
                    self.reference[i] = target;
                    if t - self.last_event[i] >= self.model.refractory_us {
                        ev.push((t.max(t0 + 1).min(t_us), x, y, pol));
                        self.last_event[i] = t;
                    }
                }
            }
            self.last_log[i] = l1;
        }
        // Noise: Poisson shot noise (either polarity) and leak (ON) events.
        let n = next_log.len() as f64;
        for (rate, leak) in [(self.model.shot_noise_hz, false), (self.model.leak_hz, true)] {
            if rate <= 0.0 {
                continue;
            }
            let expected = rate * n * dt * 1e-6;
            let count = poisson(&mut self.rng, expected);
            for _ in 0..count {
                let i = self.rng.random_range(0..next_log.len());
                let t = t0 + 1 + self.rng.random_range(0..(t_us - t0).max(1));
                let pol = if leak { 1 } else { self.rng.random_range(0..2u8) };
                if leak {
                    // A leak event moves the reference level up, like the real pixel.
                    self.reference[i] += self.c_pos[i];
                }
                ev.push((t.min(t_us), (i % self.width) as u16, (i / self.width) as u16, pol));
            }
        }
        ev.sort_unstable();
        self.last_t = t_us;
        let mut batch = EventBatch::with_capacity(ev.len());
        for (t, x, y, p) in ev {
            batch.push(t, x, y, p);
        }
        batch
    }
}

fn poisson(rng: &mut ChaCha8Rng, mean: f64) -> u64 {
    if mean <= 0.0 {
        return 0;
    }
    rand_distr::Poisson::new(mean).map(|d| d.sample(rng) as u64).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ramp_emits_delta_over_c_events_at_the_crossing_times() {
        let model = EventModel { c_pos: 0.2, c_neg: 0.2, c_sigma: 0.0, refractory_us: 0, shot_noise_hz: 0.0, leak_hz: 0.0, log_eps: 0.01 };
        let mut sim = EventSimulator::new(model, 2, vec![0.0, 0.0], 0, 1);
        // Pixel 0 rises by 1.05 over 1000 us, pixel 1 falls by 0.5.
        let ev = sim.advance(&[1.05, -0.5], 1000);
        let on: Vec<i64> = (0..ev.len()).filter(|&i| ev.x[i] == 0).map(|i| ev.t[i]).collect();
        let off: Vec<i64> = (0..ev.len()).filter(|&i| ev.x[i] == 1).map(|i| ev.t[i]).collect();
        let want: Vec<i64> = (1..=5).map(|k| (k as f64 * 0.2 / 1.05 * 1000.0).round() as i64).collect();
        assert_eq!(on, want);
        assert_eq!(off, vec![400, 800]);
        assert!(ev.p.iter().zip(&ev.x).all(|(&p, &x)| p == (x == 0) as u8));
    }
}
