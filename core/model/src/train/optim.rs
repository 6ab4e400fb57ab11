//! AdamW with global-norm gradient clipping and a state that can be saved and resumed.
//!
//! Written here rather than using `candle_nn::AdamW` because that optimizer keeps its moment
//! estimates private: a resumed run would restart them from zero and diverge from an
//! uninterrupted one. The update is the same (decoupled weight decay, bias correction).

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var, backprop::GradStore};

/// AdamW settings.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (<= 0: no clipping).
    pub clip_norm: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, clip_norm: 1.0 }
    }
}

/// The optimizer over named variables.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken (bias correction uses it).
    pub step: usize,
    /// Settings (the learning rate may change between steps).
    pub config: AdamWConfig,
}

/// Key prefixes of the optimizer state inside a training checkpoint.
const M_PREFIX: &str = "optimizer.m.";
const V_PREFIX: &str = "optimizer.v.";

impl AdamW {
    /// A fresh optimizer over `vars` (sorted by name, so the state layout is stable).
    pub fn new(mut vars: Vec<(String, Var)>, config: AdamWConfig) -> Result<Self> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<Result<Vec<_>>>()?;
        Ok(AdamW { vars, m, v, step: 0, config })
    }

    /// Global L2 norm of the gradients of the optimizer's variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut total = 0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                total += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            }
        }
        Ok(total.sqrt())
    }

    /// One update; returns the gradient norm before clipping. Variables without a gradient
    /// (not reached by this loss) keep their values and moments.
    pub fn step(&mut self, grads: &GradStore) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        let clip = if self.config.clip_norm > 0.0 && norm > self.config.clip_norm { self.config.clip_norm / norm } else { 1.0 };
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let g = (g * clip)?;
            let m = ((&self.m[i] * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            let v = ((&self.v[i] * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + c.eps)?)?;
            let decayed = (var.as_tensor() * (1.0 - c.lr * c.weight_decay))?;
            var.set(&(decayed - (update * c.lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(norm)
    }

    /// The moments as named tensors, for a training checkpoint.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("{M_PREFIX}{name}"), self.m[i].clone());
            out.insert(format!("{V_PREFIX}{name}"), self.v[i].clone());
        }
        out
    }

    /// Restores moments saved by [`AdamW::state`] and the step count; every variable must
    /// have both moments with its shape.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, step: usize) -> std::result::Result<(), crate::ModelError> {
        use crate::ModelError::Mismatch;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [(M_PREFIX, &mut self.m[i]), (V_PREFIX, &mut self.v[i])] {
                let key = format!("{prefix}{name}");
                let t = state.get(&key).ok_or_else(|| Mismatch(format!("the checkpoint has no optimizer state {key}")))?;
                if t.dims() != var.dims() {
                    return Err(Mismatch(format!("optimizer state {key} has shape {:?}, the variable {:?}", t.dims(), var.dims())));
                }
                *slot = t.to_dtype(var.dtype())?;
            }
        }
        self.step = step;
        Ok(())
    }
}
