//! The progress hook a run calls after each evaluated generation.

use std::time::Duration;

/// What an observer sees after each evaluated generation.
#[derive(Debug, Clone, Copy)]
pub struct GenerationStats {
    /// 1-based: generation 1 is the initial population.
    pub generation: usize,
    pub max_generations: usize,
    pub best: f64,
    pub mean: f64,
    pub best_so_far: f64,
    pub evaluations: u64,
    pub elapsed: Duration,
}

/// Progress hook, called on the GA's thread after each generation.
pub trait Observer {
    fn observe(&mut self, stats: &GenerationStats);
    /// Whether it wants each generation as it ends (a progress display). A device-resident
    /// run then polls the device every few generations; otherwise it reports them all at the
    /// end and waits on the device once.
    fn live(&self) -> bool {
        true
    }
}

impl Observer for () {
    fn observe(&mut self, _: &GenerationStats) {}
    fn live(&self) -> bool {
        false
    }
}

impl<F: FnMut(&GenerationStats)> Observer for F {
    fn observe(&mut self, stats: &GenerationStats) {
        self(stats)
    }
}
