//! Adapted BooST policies on the robot.
//!
//! - [`eval`]: `fiveshot eval`, success rates on the simulated UR3 in lockstep, over seeds
//!   disjoint from the demonstrations', with a 95% interval.
//! - [`execute`]: `fiveshot execute`, the policy driving any robot on the bus (the simulator or
//!   the real UR3) through the driver's motion layer, optionally recorded.
//! - [`demo`]: `fiveshot demo`, the whole five-shot pipeline in one command.

pub mod demo;
pub mod eval;
pub mod execute;
