//! skysep's learner: one fleet's PPOA2C policy (attention actor–critic) trained with PPO on
//! libtorch through tch, on CPU or CUDA (on the CPU, the update's passes are hand-written
//! around libtorch's BLAS: `fused`). It is the only crate that links libtorch; weights
//! leave it as safetensors bytes with a version, which the actors' pure-Rust inference
//! (`skysep_sim::policy::ppoa2c`) and PyTorch's `safetensors.torch.load` both read.
//! `service` and `node` serve it over gRPC as the `skysep-learner` process.

pub mod act;
pub mod adam;
pub mod board;
pub mod checkpoint;
pub mod device;
pub mod fused;
pub mod imitate;
pub mod net;
pub mod node;
pub mod ownship;
pub mod ppo;
pub mod service;

pub use checkpoint::{
    Checkpoint, CheckpointError, load as load_checkpoint, load_newest_good,
    save as save_checkpoint, save_rotating,
};
pub use net::Ppoa2cNet;
pub use ppo::{Batch, OffPolicy, PpoConfig, Trainer, UpdateStats};
