//! COSTA: offline safe meta reinforcement learning on native MuJoCo environments.
//!
//! `mujoco` wraps the C library (with `nn::dnnl`, the crate's only unsafe code); `env` builds the robots and the
//! six meta-environments on it; `config` reads the TOML files under `assets/`.

// Unsafe code only in the two FFI modules (`mujoco`, `nn::dnnl`), allowed where they are declared.
#![deny(unsafe_code)]

pub mod adapt;
pub mod algo;
pub mod collect;
pub mod config;
pub mod data;
pub mod env;
pub mod eval;
pub mod fsio;
pub mod grid;
pub mod method;
#[allow(unsafe_code)]
pub mod mujoco;
pub mod nn;
pub mod output;
pub mod progress;
pub mod report;
pub mod rng;
pub mod run;
pub mod study;
pub mod train;
