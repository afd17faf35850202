//! Cohort sweeps (docs/cluster.md): a spec of axes over the configuration, its cases numbered
//! and sharded for a cluster scheduler, one record per case, and the merge of the records.
//!
//! The library part is here: the spec, the cases, the shards, the records and the merge. The
//! `ibl-gpu sweep` command runs each case as its own `ibl-gpu` process, so that a case's result
//! is exactly what the command gives run by hand with the same configuration.

pub mod cases;
pub mod merge;
pub mod record;
pub mod shard;
pub mod spec;

pub use cases::Case;
pub use record::{Record, Status};
pub use shard::Shard;
pub use spec::{Spec, SweepCommand};

/// The fingerprint of a whole sweep from its cases' fingerprints: records of one sweep share it,
/// and a merge refuses records of another.
pub fn sweep_fingerprint(command: &str, fingerprints: &[u64]) -> u64 {
    let mut h = cases::Fnv::new();
    h.write(command.as_bytes());
    for f in fingerprints {
        h.write(&f.to_le_bytes());
    }
    h.finish()
}
