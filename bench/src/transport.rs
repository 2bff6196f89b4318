//! Transport comparison (issue 4, item 2). Owned by the transport work; see `compare`.
