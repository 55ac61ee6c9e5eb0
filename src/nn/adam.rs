//! Adam (Kingma & Ba), with optional decoupled weight decay (AdamW, Loshchilov & Hutter), whose
//! moments can be saved and restored: candle's AdamW keeps its state private, and an
//! interrupted run must resume with the optimiser it had.

use super::dnnl::{adam_update, AdamCoefficients};
use candle_core::{backprop::GradStore, DType, Device, Result, Tensor, Var};
use std::collections::HashMap;

/// Adam over a fixed list of float32 variables; one moment pair per variable, stored as f64.
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay: each step also does `p -= lr * weight_decay * p` (0: Adam).
    pub weight_decay: f64,
    first: Vec<Vec<f64>>,
    second: Vec<Vec<f64>>,
    steps: u64,
}

impl Adam {
    /// Zero moments for `vars`, betas (0.9, 0.999), eps 1e-8 (PyTorch's defaults).
    pub fn new(vars: &[Var], lr: f64) -> Adam {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            first: vars.iter().map(|v| vec![0.0; v.elem_count()]).collect(),
            second: vars.iter().map(|v| vec![0.0; v.elem_count()]).collect(),
            steps: 0,
        }
    }

    /// AdamW: `new` with decoupled weight decay.
    pub fn with_weight_decay(vars: &[Var], lr: f64, weight_decay: f64) -> Adam {
        Adam {
            weight_decay,
            ..Adam::new(vars, lr)
        }
    }

    /// Number of steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update of `vars` (the same list, in the same order, as at construction) from the
    /// gradients in `grads`; a var without a gradient is left as is. Every var must be float32
    /// (else an error, and nothing changes).
    pub fn step(&mut self, vars: &[Var], grads: &GradStore) -> Result<()> {
        assert_eq!(
            vars.len(),
            self.first.len(),
            "Adam built for another var list"
        );
        if let Some(var) = vars.iter().find(|v| v.dtype() != DType::F32) {
            candle_core::bail!("Adam: a {:?} variable; it trains float32 ones", var.dtype());
        }
        self.steps += 1;
        let t = self.steps as i32;
        let (c1, c2) = (1.0 - self.beta1.powi(t), 1.0 - self.beta2.powi(t));
        let coefficients = AdamCoefficients {
            lr: self.lr,
            weight_decay: self.weight_decay,
            beta1: self.beta1,
            beta2: self.beta2,
            correction1: c1,
            correction2: c2,
            eps: self.eps,
        };
        for ((var, m), v) in vars.iter().zip(&mut self.first).zip(&mut self.second) {
            let Some(grad) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = grad.flatten_all()?.to_vec1::<f32>()?;
            let mut p = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            adam_update(&mut p, &g, m, v, coefficients);
            var.set(&Tensor::from_vec(p, var.shape(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// The optimiser state as named tensors (`<prefix>.m<i>`, `<prefix>.v<i>`, `<prefix>.steps`).
    pub fn state(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (i, (m, v)) in self.first.iter().zip(&self.second).enumerate() {
            out.push((
                format!("{prefix}.m{i}"),
                Tensor::from_slice(m, m.len(), &Device::Cpu)?,
            ));
            out.push((
                format!("{prefix}.v{i}"),
                Tensor::from_slice(v, v.len(), &Device::Cpu)?,
            ));
        }
        out.push((
            format!("{prefix}.steps"),
            Tensor::new(&[self.steps as f64], &Device::Cpu)?,
        ));
        Ok(out)
    }

    /// Restores a state saved by [`Adam::state`]; `None` if a tensor is missing or misshapen.
    pub fn restore(&mut self, prefix: &str, tensors: &HashMap<String, Tensor>) -> Option<()> {
        let read = |name: String, len: usize| -> Option<Vec<f64>> {
            let t = tensors.get(&name)?.to_dtype(DType::F64).ok()?;
            let values = t.flatten_all().ok()?.to_vec1::<f64>().ok()?;
            (values.len() == len).then_some(values)
        };
        for i in 0..self.first.len() {
            let len = self.first[i].len();
            self.first[i] = read(format!("{prefix}.m{i}"), len)?;
            self.second[i] = read(format!("{prefix}.v{i}"), len)?;
        }
        self.steps = read(format!("{prefix}.steps"), 1)?[0] as u64;
        Some(())
    }
}

/// Step decay of a learning rate: `base * factor^(step / every)` (integer division).
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct StepDecay {
    pub base: f64,
    pub every: u64,
    pub factor: f64,
}

impl StepDecay {
    /// The learning rate after `step` optimiser steps.
    pub fn at(&self, step: u64) -> f64 {
        self.base * self.factor.powi((step / self.every.max(1)) as i32)
    }
}
