//! Learning algorithms: CPO for dataset collection, the per-task models, the context encoder,
//! context CPQ and the safe in-distribution adaptation.

pub mod cost_model;
pub mod cpo;
pub mod cpq;
pub mod cvae;
pub mod encoder;
pub mod sids;
