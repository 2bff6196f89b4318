//! hilo-bench: latency figures of hilod over the real shared-memory protocol.
//!
//! - [`scene`]: synthetic scenes of N agents driving on a real map's lanes;
//! - [`run`]: one run — a fresh hilod, S sessions stepped in lockstep, every reply timed;
//! - [`sumo_run`]: the real scenario through hilo-sumo, read back into the same figures;
//! - [`transport`]: the same step payloads and server loop over iceoryx2, a Unix domain socket
//!   and TCP loopback;
//! - [`baseline`]: the Python TraCI + numpy + onnxruntime loop against hilo-sumo;
//! - [`platform`]: how late a real-time thread wakes on this machine (the floor of any budget);
//! - [`soak`]: memory and open files of both processes over a long run with the model.

pub mod baseline;
pub mod platform;
pub mod run;
pub mod scene;
pub mod soak;
pub mod sumo_run;
pub mod transport;
