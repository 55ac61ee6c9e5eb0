//! `compute.isa`: the instruction set of the products is chosen once per process, bf16 needs
//! native, a native dataset and run record it, and our own AVX-512 kernels give the bits of
//! their baseline forms (so they need not follow the setting).

use costa::nn::dnnl::{self, AdamCoefficients, Fused, Isa};
use rand::{Rng, SeedableRng};
use std::process::Command;

mod common;

#[test]
fn the_first_product_holds_the_process_to_portable() {
    // This test binary's only in-process product: it chooses portable, which holds oneDNN to
    // AVX2 (on a CPU that has it), and the other choice is refused from then on.
    let product = dnnl::sgemm((false, false), (1, 1, 1), &[2.0], &[3.0], 1).unwrap();
    assert_eq!(product, vec![6.0]);
    assert_eq!(dnnl::current_isa(), Isa::Portable);
    if std::arch::is_x86_feature_detected!("avx2") {
        assert_eq!(dnnl::effective_isa(), "avx2");
    }
    assert!(dnnl::use_isa(Isa::Portable).is_ok());
    let conflict = dnnl::use_isa(Isa::Native).unwrap_err();
    assert_eq!(
        conflict.to_string(),
        "this process's matrix products already run with compute.isa = \"portable\"; \
         \"native\" needs a process of its own"
    );
}

#[test]
fn bf16_with_portable_is_refused_naming_the_setting() {
    let data = common::smoke_cheetah_data();
    let out = common::temp_dir("isa-bf16");
    // A smoke CheetahWalk command of `bin` asking for bf16 in the default (portable) mode.
    let bf16 = |bin: &str| {
        let mut command = Command::new(bin);
        command.args([
            "--env",
            "cheetah-walk",
            "--profile",
            "smoke",
            "--precision",
            "bf16",
        ]);
        command
    };
    let train = bf16(env!("CARGO_BIN_EXE_train"))
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out.join("run"))
        .output()
        .unwrap();
    common::one_line_error(&train, &["compute.isa", "bf16", "--set compute.isa=native"]);
    assert!(!out.join("run").exists(), "nothing written");
    let collect = bf16(env!("CARGO_BIN_EXE_collect"))
        .arg("--out")
        .arg(out.join("data"))
        .output()
        .unwrap();
    common::one_line_error(&collect, &["compute.isa", "cpo.precision"]);
    let bench = Command::new(env!("CARGO_BIN_EXE_bench"))
        .args(["value-fit", "--precision", "bf16"])
        .output()
        .unwrap();
    assert_eq!(bench.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bench.stderr).contains("--isa native"));
}

#[test]
fn native_is_recorded_in_the_dataset_and_the_run() {
    let out = common::temp_dir("isa-native");
    let native = ["--set", "compute.isa=native"];
    common::run_ok(
        Command::new(env!("CARGO_BIN_EXE_collect"))
            .args(["--env", "cheetah-walk", "--profile", "smoke", "--task", "0"])
            .args(native)
            .arg("--out")
            .arg(out.join("data")),
    );
    let info = Command::new(env!("CARGO_BIN_EXE_collect"))
        .arg("info")
        .arg(out.join("data/task0.hdf5"))
        .output()
        .unwrap();
    let info = String::from_utf8_lossy(&info.stdout);
    assert!(
        info.contains("collector cpo (native instruction set)"),
        "{info}"
    );
    // A portable rerun does not take the native collection for its own.
    let again = Command::new(env!("CARGO_BIN_EXE_collect"))
        .args([
            "--env",
            "cheetah-walk",
            "--profile",
            "smoke",
            "--task",
            "0",
            "--resume",
        ])
        .arg("--out")
        .arg(out.join("data"))
        .output()
        .unwrap();
    assert!(!again.status.success());
    // A native run says so in its config.toml, and its per-task models are not portable's.
    let data = common::smoke_cheetah_data();
    let train = |dir: &str, extra: &[&str]| {
        common::run_ok(
            Command::new(env!("CARGO_BIN_EXE_train"))
                .args(["--env", "cheetah-walk", "--profile", "smoke"])
                .args(extra)
                .arg("--data")
                .arg(data)
                .arg("--per-task-dir")
                .arg(out.join("per-task"))
                .arg("--out")
                .arg(out.join(dir)),
        )
    };
    train("native", &native);
    train("portable", &[]);
    let config = std::fs::read_to_string(out.join("native/config.toml")).unwrap();
    assert!(config.contains("[compute]\nisa = \"native\""), "{config}");
    let portable = std::fs::read_to_string(out.join("portable/config.toml")).unwrap();
    assert!(!portable.contains("[compute]"), "{portable}");
    let models = std::fs::read_dir(out.join("per-task")).unwrap().count();
    assert_eq!(models, 2, "one per-task directory per instruction set");
    let _ = std::fs::remove_dir_all(&out);
}

/// Random values with the special ones mixed in: signed zeros, infinities, a NaN, subnormals,
/// bf16 rounding ties, tanh's clamp.
fn values(rng: &mut rand_chacha::ChaCha8Rng, n: usize) -> Vec<f32> {
    let special = [
        0.0,
        -0.0,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        1e-40,
        -1e-40,
        f32::from_bits(0x3f80_8000),
        f32::from_bits(0x3f81_8000),
        7.905_311,
        -9.0,
    ];
    (0..n)
        .map(|i| match i % 7 {
            0 => special[(i / 7) % special.len()],
            _ => rng.random_range(-4.0f32..4.0),
        })
        .collect()
}

/// The bits of each value, every NaN as one: a NaN's sign and payload are not part of its
/// value (Rust leaves them unspecified, and x86 gives an invalid operation's NaN one sign
/// whichever order a sum's operands come in), so the forms may differ there alone.
fn bits(v: &[f32]) -> Vec<u32> {
    v.iter()
        .map(|x| if x.is_nan() { u32::MAX } else { x.to_bits() })
        .collect()
}

/// [`bits`] of bf16 values.
fn widen(b: Vec<u16>) -> Vec<u32> {
    bits(&b.into_iter().map(dnnl::bf16_value).collect::<Vec<_>>())
}

/// `f`'s result with this thread's kernels in their AVX-512 form (where the CPU has it) equals
/// its result in their baseline form.
fn same_bits(name: String, f: &dyn Fn() -> Vec<u32>) {
    let baseline = dnnl::with_baseline_kernels(f);
    assert_eq!(
        f(),
        baseline,
        "{name}: the AVX-512 form differs from the baseline"
    );
}

#[test]
fn the_wide_kernels_give_the_baseline_bits() {
    if !dnnl::wide_kernels_available() {
        eprintln!("this CPU has no AVX-512: both forms are the baseline one, trivially equal");
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    // Widths around the vector lengths, rows enough for every tail.
    for (rows, cols) in [(37, 1), (29, 15), (13, 16), (11, 17), (5, 33), (3, 256)] {
        let n = rows * cols;
        let (y, g, bias, x) = (
            values(&mut rng, n),
            values(&mut rng, n),
            values(&mut rng, cols),
            values(&mut rng, n),
        );
        let y_bits = dnnl::to_bf16_bits(&y);
        same_bits("round_into".into(), &|| widen(dnnl::to_bf16_bits(&y)));
        for act in [Fused::Identity, Fused::Relu, Fused::Tanh] {
            let name = |f: &str| format!("{f} {act:?} {rows}x{cols}");
            same_bits(name("bias_activation"), &|| {
                let mut out = y.clone();
                dnnl::bias_activation(act, &mut out, &bias);
                bits(&out)
            });
            same_bits(name("bias_activation_bits"), &|| {
                let mut out = vec![0u16; n];
                dnnl::bias_activation_bits(act, &y, &bias, &mut out);
                widen(out)
            });
            same_bits(name("pre_activation_grad_bits"), &|| {
                let (mut out, mut sums) = (vec![0u16; n], bias.clone());
                dnnl::pre_activation_grad_bits(act, &g, &y_bits, &mut out, &mut sums);
                [widen(out), bits(&sums)].concat()
            });
            same_bits(name("pre_activation_grad"), &|| {
                let (mut out, mut sums) = (vec![0u16; n], bias.clone());
                dnnl::pre_activation_grad(act, &g, &y, &mut out, &mut sums);
                [widen(out), bits(&sums)].concat()
            });
            same_bits(name("pre_activation_grad_f32"), &|| {
                let (mut out, mut sums) = (vec![0.0f32; n], bias.clone());
                dnnl::pre_activation_grad_f32(act, &g, &y, &mut out, &mut sums);
                [bits(&out), bits(&sums)].concat()
            });
            same_bits(name("pre_activation_grad_in_place"), &|| {
                let (mut out, mut sums) = (g.clone(), bias.clone());
                dnnl::pre_activation_grad_in_place(act, &mut out, &y, &mut sums);
                [bits(&out), bits(&sums)].concat()
            });
            same_bits(name("tangent_activation"), &|| {
                let mut out = x.clone();
                dnnl::tangent_activation(act, &mut out, &bias, &y);
                bits(&out)
            });
        }
        same_bits("add_assign".into(), &|| {
            let mut out = y.clone();
            dnnl::add_assign(&mut out, &x);
            bits(&out)
        });
        same_bits("scale_columns".into(), &|| {
            let mut out = y.clone();
            dnnl::scale_columns(&mut out, &bias);
            bits(&out)
        });
        let coefficients = AdamCoefficients {
            lr: 3e-4,
            weight_decay: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            correction1: 0.1,
            correction2: 0.001,
            eps: 1e-8,
        };
        same_bits("adam_update".into(), &|| {
            let mut p = y.clone();
            let mut m: Vec<f64> = x.iter().map(|&v| f64::from(v) * 0.1).collect();
            let mut v: Vec<f64> = x.iter().map(|&v| f64::from(v * v)).collect();
            dnnl::adam_update(&mut p, &g, &mut m, &mut v, coefficients);
            let halves = |a: &[f64]| {
                a.iter()
                    .flat_map(|x| match x.is_nan() {
                        true => [u32::MAX; 2],
                        false => [x.to_bits() as u32, (x.to_bits() >> 32) as u32],
                    })
                    .collect::<Vec<_>>()
            };
            [bits(&p), halves(&m), halves(&v)].concat()
        });
    }
}
