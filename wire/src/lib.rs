//! hilo's wire protocol, shared by the daemon (`hilod`), the SUMO bridge (`hilo-sumo`) and any
//! other client. It depends on iceoryx2 only: a client never pulls in ONNX Runtime or Python.
//!
//! ```no_run
//! use hilo_wire::{service, types::*};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let node = service::node("my-client", false)?;
//! let names = service::ServiceNames::new("hilo");
//! let step = service::step_service(&node, &names)?;
//! let client = step.client_builder().initial_max_slice_len(1024).create()?;
//! let mut req = client.loan_slice_uninit(1)?;
//! req.user_header_mut().session = 1;
//! let req = req.write_from_fn(|_| AgentState::default());
//! let _pending = req.send()?;
//! # Ok(())
//! # }
//! ```
#![warn(missing_docs)]

pub mod client;
pub mod kinematics;
pub mod origin;
pub mod quantile;
pub mod rng;
pub mod service;
pub mod types;

pub use origin::Origin;
pub use types::*;
