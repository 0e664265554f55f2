//! The simulated UR3: the robot for CI, laptops, data generation and evaluation.
//!
//! - [`scene`] assembles the MJCF: the robot from `fiveshot-robot` on a table, lights, the front
//!   camera on a tripod, task objects.
//! - [`Sim`] steps MuJoCo at the controller rate under the same `fiveshot-motion` controller the
//!   real driver runs, and renders the front and wrist cameras offscreen (EGL; Mesa llvmpipe on
//!   CPU) at 30 Hz of simulation time.
//! - [`driver::run`] (`fiveshot sim`) puts it on the bus with the same keys and types as the real
//!   robot, stamped with simulation time, in real time or as fast as possible; [`messages`]
//!   builds what it publishes, so in-process recorders (`fiveshot corpus`) write the same.
//! - [`episode`] runs a task's expert in lockstep with a [`Sim`], without the bus; an
//!   [`EpisodeObserver`] sees every target and cycle (the corpus records them).

pub mod driver;
pub mod episode;
pub mod messages;
pub mod scene;
mod sim;

pub use driver::{DriverError, RunReport, SimArgs, run};
pub use episode::{EpisodeLimits, EpisodeObserver, EpisodeOutcome, run_expert_episode};
pub use fiveshot_motion::TargetOutcome;
pub use sim::{Frame, RobotState, Sim, SimConfig, SimError};
