//! hilo-sumo, the SUMO bridge of hilo: it embeds CPython (pyo3) to drive a real SUMO simulation
//! through libsumo and, every step, asks `hilod` over iceoryx2 shared memory for the control of
//! each vehicle it drives; controls are applied through the kinematic bicycle model of
//! [`hilo_wire::kinematics`].
//!
//! The modules, by role: [`python`] (the embedded interpreter), [`sumo`] (libsumo calls), [`map`]
//! (the map upload and signal slots), [`scene`] (agent states), [`signals`] (SUMO's signal letters as the wire's codes), [`selection`] (which vehicles hilo
//! controls), [`client`] (the daemon connection), [`daemon`] (the run's daemon and its session), [`control`] (applying controls), [`footprint`]
//! and [`metrics`] (the closed-loop metrics), [`summary`] (result files), [`spawn`] (starting the
//! daemon), [`supervisor`] (restarting it), [`scenario`] (what `--scenario` names), [`run`] (the stepping loop), [`record`] (the
//! dataset manifest) and [`cli`] (the command line).
//!
//! ```
//! use hilo_bridge::footprint::{Footprint, time_to_collision};
//! use nalgebra::Vector2;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! // a car 10 m behind a stopped one, closing at 10 m/s: contact in 1 s
//! let lead = Footprint::from_front(20.0, 0.0, 0.0, 5.0, 1.8);
//! let follower = Footprint::from_front(5.0, 0.0, 0.0, 5.0, 1.8);
//! let ttc = time_to_collision(&follower, Vector2::new(10.0, 0.0), &lead, Vector2::zeros(), 1.5)
//!     .ok_or("no contact within the horizon")?;
//! assert!((ttc - 1.0).abs() < 1e-4);
//! # Ok(())
//! # }
//! ```
#![warn(missing_docs)]

pub mod cli;
pub mod client;
pub mod control;
pub mod daemon;
pub mod footprint;
pub mod map;
pub mod metrics;
pub mod python;
pub mod record;
pub mod run;
pub mod scenario;
pub mod scene;
pub mod selection;
pub mod signals;
pub mod spawn;
pub mod summary;
pub mod sumo;
pub mod supervisor;
