//! Learning algorithms: CPO for dataset collection (and, in later issues, the per-task models,
//! the context encoder, CPQ and adaptation).

pub mod collect;
pub mod cost_model;
pub mod cpo;
pub mod cpq;
pub mod cvae;
pub mod encoder;
