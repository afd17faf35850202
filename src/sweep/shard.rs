//! Which cases a process runs: shard I of N takes the cases congruent to I mod N, from a flag or
//! from the scheduler's array variables (docs/cluster.md).

use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The whole sweep as one shard.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    pub fn new(index: usize, count: usize) -> Result<Shard> {
        if count == 0 {
            return Err(Error::invalid(
                "shard",
                "the shard count must be at least 1",
            ));
        }
        if index >= count {
            return Err(Error::invalid(
                "shard",
                format!("{index}/{count}: the index must be below the count (0 <= I < N)"),
            ));
        }
        Ok(Shard { index, count })
    }

    /// `I/N`.
    pub fn parse(text: &str) -> Result<Shard> {
        let (i, n) = text
            .split_once('/')
            .ok_or_else(|| Error::invalid("shard", format!("'{text}': expected I/N or auto")))?;
        let num = |s: &str| {
            s.trim().parse::<usize>().map_err(|_| {
                Error::invalid(
                    "shard",
                    format!("'{text}': expected I/N with whole numbers"),
                )
            })
        };
        Shard::new(num(i)?, num(n)?)
    }

    /// The shard a scheduler's variables name: Slurm's job array (index (SLURM_ARRAY_TASK_ID -
    /// SLURM_ARRAY_TASK_MIN) / SLURM_ARRAY_TASK_STEP, MIN 0 and STEP 1 when absent, count
    /// SLURM_ARRAY_TASK_COUNT), or a Kubernetes Indexed Job's JOB_COMPLETION_INDEX with the
    /// count from `shards` or IBL_GPU_SHARDS. `var` reads a variable (the environment, or a
    /// test's table).
    pub fn from_env(var: impl Fn(&str) -> Option<String>, shards: Option<usize>) -> Result<Shard> {
        let num = |name: &str| -> Result<Option<usize>> {
            match var(name) {
                None => Ok(None),
                Some(v) if v.trim().is_empty() => Ok(None),
                Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| {
                    Error::invalid("shard", format!("{name}='{v}' is not a whole number"))
                }),
            }
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let step = num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1).max(1);
            let count = num("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| {
                Error::invalid(
                    "shard",
                    "SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not",
                )
            })?;
            if id < min || (id - min) % step != 0 {
                return Err(Error::invalid(
                    "shard",
                    format!(
                        "SLURM_ARRAY_TASK_ID {id} is not MIN {min} plus a multiple of STEP {step}"
                    ),
                ));
            }
            let count = shards.unwrap_or(count);
            return Shard::new((id - min) / step, count);
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = match shards {
                Some(n) => n,
                None => num("IBL_GPU_SHARDS")?.ok_or_else(|| {
                    Error::invalid(
                        "shard",
                        "JOB_COMPLETION_INDEX is set: give the shard count with --shards N or IBL_GPU_SHARDS",
                    )
                })?,
            };
            return Shard::new(index, count);
        }
        Err(Error::invalid(
            "shard",
            "auto: neither SLURM_ARRAY_TASK_ID (a Slurm job array) nor JOB_COMPLETION_INDEX (a Kubernetes Indexed Job) is set",
        ))
    }

    pub fn contains(&self, case: usize) -> bool {
        case % self.count == self.index
    }
}
