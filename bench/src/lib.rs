//! hilo-bench: latency figures of hilod over the real shared-memory protocol.
//!
//! - [`transport`]: the same step payloads and server loop over iceoryx2, a Unix domain socket
//!   and TCP loopback.

pub mod transport;
