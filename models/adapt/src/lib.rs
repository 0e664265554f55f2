//! From recorded episodes to BooST training data (issue 11's offline half).
//!
//! - [`actions`]: the relative action and proprioception vectors the models see.
//! - [`features`]: frozen-backbone tokens of every sample's two cameras, cached per episode.
//! - [`data`]: Stage I and Stage II batches (the latter with the frozen encoder's labels).
//! - [`load`], [`pretrain`], [`adapt`]: the `pretrain` and `adapt` commands.
//! - [`probe`]: `fiveshot probe`, offline scores of skills and policies on held-out episodes.
//! - [`runtime`]: a policy folder turned into action chunks and a smooth target stream.

pub mod actions;
pub mod adapt;
pub mod data;
pub mod features;
pub mod load;
pub mod pretrain;
pub mod probe;
pub mod runtime;
