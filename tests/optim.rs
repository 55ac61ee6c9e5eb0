//! Our checkpointable Adam/AdamW against hand-computed steps, its state round trip, and the
//! step-decay schedule.

use candle_core::{Device, Tensor, Var};
use costa::nn::adam::{Adam, StepDecay};

fn var(v: &[f32]) -> Var {
    Var::from_tensor(&Tensor::new(v, &Device::Cpu).unwrap()).unwrap()
}

fn values(v: &Var) -> Vec<f32> {
    v.as_tensor().to_vec1().unwrap()
}

/// Loss sum(p^2 / 2): the gradient is p.
fn step(opt: &mut Adam, p: &Var) {
    let loss = (p.as_tensor().sqr().unwrap().sum_all().unwrap() * 0.5).unwrap();
    opt.step(std::slice::from_ref(p), &loss.backward().unwrap())
        .unwrap();
}

#[test]
fn first_adam_steps_by_hand() {
    // Bias-corrected first step: m_hat = g, v_hat = g^2, so the step is lr * g / (|g| + eps).
    let p = var(&[2.0, -0.5]);
    let mut opt = Adam::new(std::slice::from_ref(&p), 0.1);
    step(&mut opt, &p);
    let got = values(&p);
    assert!(
        (got[0] - 1.9).abs() < 1e-6 && (got[1] - -0.4).abs() < 1e-6,
        "{got:?}"
    );
    // Second step on g = (1.9, -0.4): m = 0.1 g2 + 0.09 g1 ... by the formulas.
    let (g1, g2) = (2.0f64, 1.9f64);
    let m = 0.9 * 0.1 * g1 + 0.1 * g2;
    let v = 0.999 * 0.001 * g1 * g1 + 0.001 * g2 * g2;
    let (m_hat, v_hat) = (m / (1.0 - 0.81), v / (1.0 - 0.999f64.powi(2)));
    let want = g2 - 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
    step(&mut opt, &p);
    assert!(
        (values(&p)[0] as f64 - want).abs() < 1e-5,
        "{} vs {want}",
        values(&p)[0]
    );
    assert_eq!(opt.steps(), 2);
}

#[test]
fn adamw_decays_weights_decoupled_from_the_gradient() {
    let p = var(&[2.0]);
    let mut opt = Adam::with_weight_decay(std::slice::from_ref(&p), 0.1, 0.01);
    step(&mut opt, &p);
    // p * (1 - lr * wd) - lr * sign(g): 2 * 0.999 - 0.1.
    assert!(
        (values(&p)[0] - (2.0 * 0.999 - 0.1)).abs() < 1e-6,
        "{:?}",
        values(&p)
    );
}

#[test]
fn a_long_parameter_steps_value_by_value_as_the_formulas_say() {
    // 37 values: the AVX-512 loop's 8-wide body and its remainder; AdamW, three steps of
    // gradients that change sign and size. Each value is the formulas' float64 arithmetic
    // rounded to float32 once, exactly.
    let start: Vec<f32> = (0..37).map(|i| (i as f32 - 18.0) * 0.37).collect();
    let p = var(&start);
    let (lr, wd) = (0.05, 0.01);
    let mut opt = Adam::with_weight_decay(std::slice::from_ref(&p), lr, wd);
    let mut want: Vec<f32> = start.clone();
    let (mut m, mut v) = (vec![0.0f64; 37], vec![0.0f64; 37]);
    for t in 1..=3 {
        let g: Vec<f32> = (0..37)
            .map(|i| ((i * 7 + t * 3) % 11) as f32 - 5.0 + 0.125 * t as f32)
            .collect();
        let mut grads = candle_core::backprop::GradStore::default();
        grads.insert(
            p.as_tensor(),
            Tensor::new(g.as_slice(), &Device::Cpu).unwrap(),
        );
        opt.step(std::slice::from_ref(&p), &grads).unwrap();
        let (c1, c2) = (1.0 - 0.9f64.powi(t), 1.0 - 0.999f64.powi(t));
        for i in 0..37 {
            let (g, mut x) = (g[i] as f64, want[i] as f64);
            x -= lr * wd * x;
            m[i] = 0.9 * m[i] + (1.0 - 0.9) * g;
            v[i] = 0.999 * v[i] + (1.0 - 0.999) * g * g;
            x -= lr * (m[i] / c1) / ((v[i] / c2).sqrt() + 1e-8);
            want[i] = x as f32;
        }
        assert_eq!(values(&p), want, "step {t}");
    }
}

#[test]
fn a_float64_variable_is_refused_with_its_type() {
    let p = Var::from_tensor(&Tensor::new(&[1.0f64, 2.0], &Device::Cpu).unwrap()).unwrap();
    let mut opt = Adam::new(std::slice::from_ref(&p), 0.1);
    let loss = p.as_tensor().sqr().unwrap().sum_all().unwrap();
    let err = opt
        .step(std::slice::from_ref(&p), &loss.backward().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("F64") && err.contains("float32"), "{err}");
    assert_eq!(
        p.as_tensor().to_vec1::<f64>().unwrap(),
        [1.0, 2.0],
        "left as it was"
    );
}

#[test]
fn optimiser_state_round_trips() {
    let p = var(&[1.0, 2.0, 3.0]);
    let mut a = Adam::new(std::slice::from_ref(&p), 0.01);
    for _ in 0..3 {
        step(&mut a, &p);
    }
    let saved: std::collections::HashMap<String, Tensor> =
        a.state("opt").unwrap().into_iter().collect();
    let q = var(&values(&p));
    let mut b = Adam::new(std::slice::from_ref(&q), 0.01);
    b.restore("opt", &saved).expect("state restores");
    assert_eq!(b.steps(), 3);
    step(&mut a, &p);
    step(&mut b, &q);
    assert_eq!(
        values(&p),
        values(&q),
        "the restored optimiser continues identically"
    );
    assert!(
        b.restore("other", &saved).is_none(),
        "a missing prefix is detected"
    );
}

#[test]
fn step_decay_schedule() {
    let s = StepDecay {
        base: 1e-4,
        every: 2000,
        factor: 0.9,
    };
    assert_eq!(s.at(0), 1e-4);
    assert_eq!(s.at(1999), 1e-4);
    assert!((s.at(2000) - 0.9e-4).abs() < 1e-18);
    assert!((s.at(4500) - 0.81e-4).abs() < 1e-18);
}
