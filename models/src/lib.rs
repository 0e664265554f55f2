//! BooST in candle (paper: "BooST: Bridging Semantics and Motions for Efficient Skill
//! Transfer", Sec. III-IV).
//!
//! - [`stage1`]: the cross-modal VQ-VAE skill encoder (task-aware cross-attention over frozen
//!   backbone tokens, temporal transformer, action encoder, shared residual VQ with the rotation
//!   trick, action decoder) and its alternating trainer.
//! - [`stage2`]: the downstream skill prior `p_psi(z | O, l)` and the BAKU-style low-level policy
//!   `pi_theta(a | sg(z), O)`, trained from a handful of demonstrations with the frozen encoder's
//!   labels.
//! - [`rvq`], [`nn`], [`train`], [`checkpoint`], [`init`], [`threads`]: the parts they share.
//!
//! The models take backbone features as tensors; the frozen backbones themselves (EfficientNet-
//! Lite0, MiniLM, CLIP) live in `fiveshot-backbones`. Design choices the paper leaves open are in
//! docs/MODELS.md.

// candle's convention: `VarBuilder`s (a cheap Arc handle) are passed by value down the module tree.
#![allow(clippy::needless_pass_by_value)]

pub mod checkpoint;
pub mod init;
pub mod nn;
pub mod norm;
pub mod rvq;
pub mod stage1;
pub mod stage2;
pub mod threads;
pub mod train;

pub use checkpoint::CheckpointError;
