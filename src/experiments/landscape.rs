//! The cost landscape: J on a dense grid of the box through the batch evaluator, the grid's
//! minimum made precise in f64 (re-scoring, then pattern search), and the three axis-aligned
//! slices through it: the brute-force check that a GA found the global basin. Each slice also
//! carries its Ms layer (the f32 batch's Ms and Nyquist stability per point, docs/model.md
//! section 8): the region where the loop is stable with Ms at most a level, drawn over J.

use std::time::Instant;

use serde::Serialize;

use crate::control::controller::Gains;
use crate::error::{Error, Result};
use crate::eval::batch::{BatchEvaluator, Population, Problem, cost_f64};
use crate::eval::select::DeviceInfo;
use crate::experiments::{EvaluatorFactory, StudyObserver};
use crate::freq::batch::{MarginBatch, MarginOut};
use crate::ga::Bounds;
use crate::ga::grid::{Grid, Scan, linspace, minimum, scan};
use crate::ga::local::RefineOptions;

/// Grid points per evaluator call: a few MB of gains, enough to fill a GPU.
const CHUNK: usize = 1 << 18;

/// Lowest f32 grid points re-scored in f64, and of those the best that start a pattern search.
const CANDIDATES: usize = 64;
const STARTS: usize = 8;

/// One plane through the minimum: genes `a` (x) and `b` (y) vary over the grid, the third is
/// fixed.
#[derive(Debug, Clone)]
pub struct Slice {
    pub a: usize,
    pub b: usize,
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// f32 J, ys-major: values[iy * xs.len() + ix].
    pub values: Vec<f64>,
    /// The f32 batch's Ms at each point (same layout; the worst over the problem's scenarios).
    pub ms: Vec<f64>,
    /// Closed-loop stable at each point (Nyquist count of the batch, on every scenario).
    pub stable: Vec<bool>,
}

impl Slice {
    /// Points that are stable with Ms at most `level`.
    pub fn feasible(&self, level: f64) -> Vec<bool> {
        self.ms
            .iter()
            .zip(&self.stable)
            .map(|(&m, &s)| s && m <= level)
            .collect()
    }
}

/// The Ms layer's summary: the level drawn, and per slice the share of stable and of feasible
/// points.
#[derive(Debug, Clone, Serialize)]
pub struct MsLayer {
    pub ms_level: f64,
    pub slices: Vec<MsSlice>,
}

#[derive(Debug, Clone, Serialize)]
pub struct MsSlice {
    /// The two genes varied (0 kp, 1 kd, 2 ki).
    pub genes: [usize; 2],
    pub stable_fraction: f64,
    /// Stable and Ms <= ms_level.
    pub feasible_fraction: f64,
    /// The lowest f32 J among the feasible points (None: no feasible point).
    pub feasible_min_j_f32: Option<f64>,
}

/// The grid as run.
#[derive(Debug, Clone, Serialize)]
pub struct GridInfo {
    pub n: [usize; 3],
    pub points: usize,
    pub bounds: Bounds,
}

/// The lowest grid point by f64 J.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct GridMinimum {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
    /// f64 J at the point.
    pub j: f64,
    /// The lowest f32 value of the whole grid.
    pub j_f32: f64,
}

/// The minimum after pattern search in f64.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Minimum {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
    pub j: f64,
    pub evaluations: usize,
}

/// The study's report.
#[derive(Debug, Clone, Serialize)]
pub struct LandscapeReport {
    pub version: &'static str,
    pub command: &'static str,
    pub grid: GridInfo,
    pub grid_minimum: GridMinimum,
    pub minimum: Minimum,
    pub j_paper_gains: f64,
    pub elapsed_s: f64,
    pub evaluations_per_s: f64,
    pub device: DeviceInfo,
    pub ms_layer: MsLayer,
    /// Every grid point's f32 J.
    #[serde(skip)]
    pub scan: Scan,
    /// kp-kd, kp-ki and kd-ki through the refined minimum.
    #[serde(skip)]
    pub slices: Vec<Slice>,
}

impl LandscapeReport {
    pub fn minimum_gains(&self) -> Gains {
        Gains::new(self.minimum.kp, self.minimum.kd, self.minimum.ki)
    }
}

/// The Ms level a landscape draws when none is asked for.
pub const DEFAULT_MS_LEVEL: f64 = 1.4;

/// J of `problem` on an `n`^3 grid of `bounds`, telling `observer` how many points are done;
/// the slices' Ms layer at [`DEFAULT_MS_LEVEL`].
pub fn run(
    problem: &Problem,
    n: usize,
    bounds: &Bounds,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<LandscapeReport> {
    run_with_level(problem, n, bounds, DEFAULT_MS_LEVEL, evaluators, observer)
}

/// [`run`] with the Ms layer's level `ms_level` (> 1).
pub fn run_with_level(
    problem: &Problem,
    n: usize,
    bounds: &Bounds,
    ms_level: f64,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<LandscapeReport> {
    if !(ms_level.is_finite() && ms_level > 1.0) {
        return Err(Error::invalid(
            "ms-max",
            format!("{ms_level} must be a finite number > 1 (Ms of any loop is at least 1)"),
        ));
    }
    let margins = MarginBatch::new(&problem.scenarios)?;
    crate::limits::grid(n)?;
    let grid = Grid::new([n; 3], *bounds)?;
    let (mut ev, device) = evaluators.open(problem)?;
    let t0 = Instant::now();
    let sc = scan(&grid, ev.as_mut(), CHUNK, &mut |done, total| {
        observer.advance(done as u64, total as u64, t0.elapsed(), &String::new)
    })?;
    let (grid_best, refined) = minimum(problem, &sc, CANDIDATES, STARTS, &RefineOptions::default())
        .ok_or_else(|| Error::invalid("grid", "the grid has no points"))?;
    let grid_best_f32 = sc.costs[sc.lowest(1)[0]] as f64;
    let j_paper = cost_f64(problem, Gains::PAPER);
    let m = refined.gains;
    let mut slices = Vec::new();
    for (i, j) in [(0, 1), (0, 2), (1, 2)] {
        slices.push(slice(ev.as_mut(), &margins, bounds, n, m, i, j)?);
    }
    let ms_layer = MsLayer {
        ms_level,
        slices: slices
            .iter()
            .map(|s| {
                let feasible = s.feasible(ms_level);
                let count = |v: &[bool]| v.iter().filter(|&&b| b).count() as f64;
                let total = s.values.len().max(1) as f64;
                MsSlice {
                    genes: [s.a, s.b],
                    stable_fraction: count(&s.stable) / total,
                    feasible_fraction: count(&feasible) / total,
                    feasible_min_j_f32: s
                        .values
                        .iter()
                        .zip(&feasible)
                        .filter(|(_, f)| **f)
                        .map(|(v, _)| *v)
                        .min_by(f64::total_cmp),
                }
            })
            .collect(),
    };
    Ok(LandscapeReport {
        version: crate::VERSION,
        command: "landscape",
        grid: GridInfo {
            n: grid.n,
            points: grid.len(),
            bounds: *bounds,
        },
        grid_minimum: GridMinimum {
            kp: grid_best.0.kp,
            kd: grid_best.0.kd,
            ki: grid_best.0.ki,
            j: grid_best.1,
            j_f32: grid_best_f32,
        },
        minimum: Minimum {
            kp: m.kp,
            kd: m.kd,
            ki: m.ki,
            j: refined.cost,
            evaluations: refined.evaluations,
        },
        j_paper_gains: j_paper,
        elapsed_s: sc.elapsed.as_secs_f64(),
        evaluations_per_s: sc.evaluations_per_second(),
        device,
        ms_layer,
        scan: sc,
        slices,
    })
}

fn slice(
    ev: &mut dyn BatchEvaluator,
    margins: &MarginBatch,
    bounds: &Bounds,
    n: usize,
    at: Gains,
    a: usize,
    b: usize,
) -> Result<Slice> {
    let ra = bounds.range(a);
    let rb = bounds.range(b);
    let xs = linspace(ra[0], ra[1], n);
    let ys = linspace(rb[0], rb[1], n);
    let mut pop = Population::default();
    for &y in &ys {
        for &x in &xs {
            let mut g = at.as_array();
            g[a] = x;
            g[b] = y;
            pop.kp.push(g[0] as f32);
            pop.kd.push(g[1] as f32);
            pop.ki.push(g[2] as f32);
        }
    }
    let mut out = vec![0.0f32; pop.len()];
    ev.evaluate(&pop, &mut out)?;
    let mut mo = vec![MarginOut::NON_FINITE; pop.len()];
    margins.evaluate(&pop.kp, &pop.kd, &pop.ki, &mut mo)?;
    Ok(Slice {
        a,
        b,
        xs,
        ys,
        values: out.into_iter().map(|v| v as f64).collect(),
        ms: mo.iter().map(|o| o.ms as f64).collect(),
        stable: mo.iter().map(|o| o.stable == 1).collect(),
    })
}
