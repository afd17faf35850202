//! Every shader parses and validates with naga without a device, and the WGSL structs the host
//! shares with it (src/sim/layout.rs) have exactly the Rust layouts (size and every member
//! offset), as have the shared codes their values.

use std::mem::{offset_of, size_of};

use ibl_gpu::eval::gpu::evaluator::SHADER;
use ibl_gpu::sim::layout::{DispatchParams, ScenarioParams, StepMetrics};

fn parse(src: &str, name: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name} does not validate: {e:?}"));
    module
}

/// (size, [(member name, offset)]) of the WGSL struct `name`.
fn layout(module: &naga::Module, name: &str) -> (u32, Vec<(String, u32)>) {
    for (_, ty) in module.types.iter() {
        if ty.name.as_deref() == Some(name)
            && let naga::TypeInner::Struct { members, span } = &ty.inner
        {
            let m = members
                .iter()
                .map(|m| (m.name.clone().unwrap_or_default(), m.offset))
                .collect();
            return (*span, m);
        }
    }
    panic!("no struct {name} in the shader");
}

fn check(module: &naga::Module, wgsl: &str, size: usize, rust: &[(&str, usize)]) {
    let (span, members) = layout(module, wgsl);
    assert_eq!(span as usize, size, "size of {wgsl}");
    assert_eq!(
        members.len(),
        rust.len(),
        "member count of {wgsl}: {members:?}"
    );
    for ((wname, woff), (rname, roff)) in members.iter().zip(rust) {
        assert_eq!(wname, rname, "member order of {wgsl}");
        assert_eq!(*woff as usize, *roff, "offset of {wgsl}.{wname}");
    }
}

/// The literal value of the WGSL `const name`.
fn literal(m: &naga::Module, name: &str) -> naga::Literal {
    let (_, c) = m
        .constants
        .iter()
        .find(|(_, c)| c.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("no const {name}"));
    match m.global_expressions[c.init] {
        naga::Expression::Literal(l) => l,
        ref e => panic!("{name} is {e:?}"),
    }
}

fn u32_const(m: &naga::Module, name: &str) -> u32 {
    match literal(m, name) {
        naga::Literal::U32(v) => v,
        l => panic!("{name} is {l:?}"),
    }
}

fn f32_const(m: &naga::Module, name: &str) -> f32 {
    match literal(m, name) {
        naga::Literal::F32(v) => v,
        l => panic!("{name} is {l:?}"),
    }
}

#[test]
fn every_shader_parses_and_validates() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            let src = std::fs::read_to_string(&path).unwrap();
            parse(&src, &path.display().to_string());
            n += 1;
        }
    }
    assert!(n >= 1, "no shader in {}", dir.display());
    // The evaluator compiles in the same text.
    let on_disk = std::fs::read_to_string(dir.join("evaluate.wgsl")).unwrap();
    assert_eq!(on_disk, SHADER);
}

#[test]
fn scenario_struct_matches_scenario_params() {
    let m = parse(SHADER, "evaluate.wgsl");
    type P = ScenarioParams;
    check(
        &m,
        "Scenario",
        size_of::<P>(),
        &[
            ("phi", offset_of!(P, phi)),
            ("gamma_a", offset_of!(P, gamma_a)),
            ("gamma_b", offset_of!(P, gamma_b)),
            ("c", offset_of!(P, c)),
            ("w", offset_of!(P, w)),
            ("cv", offset_of!(P, cv)),
            ("order", offset_of!(P, order)),
            ("delay", offset_of!(P, delay)),
            ("horizon", offset_of!(P, horizon)),
            ("flags", offset_of!(P, flags)),
            ("anti_windup", offset_of!(P, anti_windup)),
            ("cost_kind", offset_of!(P, cost_kind)),
            ("window_start", offset_of!(P, window_start)),
            ("ref_offset", offset_of!(P, ref_offset)),
            ("ref_len", offset_of!(P, ref_len)),
            ("ff_offset", offset_of!(P, ff_offset)),
            ("ff_len", offset_of!(P, ff_len)),
            ("actuator", offset_of!(P, actuator)),
            ("ts", offset_of!(P, ts)),
            ("u_min", offset_of!(P, u_min)),
            ("u_max", offset_of!(P, u_max)),
            ("ref_amplitude", offset_of!(P, ref_amplitude)),
            ("beta", offset_of!(P, beta)),
            ("d_alpha", offset_of!(P, d_alpha)),
            ("d_gain", offset_of!(P, d_gain)),
            ("kb_ts", offset_of!(P, kb_ts)),
            ("band", offset_of!(P, band)),
            ("tu_offset", offset_of!(P, tu_offset)),
            ("torque_weight", offset_of!(P, torque_weight)),
            ("weight", offset_of!(P, weight)),
            ("damper_max", offset_of!(P, damper_max)),
            ("damper_off", offset_of!(P, damper_off)),
            ("drive_offset", offset_of!(P, drive_offset)),
            ("drive_len", offset_of!(P, drive_len)),
        ],
    );
    // An array<Scenario> element is exactly one ScenarioParams: the stride is the size.
    assert_eq!(size_of::<P>() % 16, 0);
}

/// The structs the buffers hold are exactly the three checked here: a struct added to a binding
/// needs its `#[repr(C)]` twin in src/sim/layout.rs and a check in this file.
#[test]
fn every_bound_struct_is_checked() {
    let m = parse(SHADER, "evaluate.wgsl");
    let mut bound: Vec<String> = m
        .global_variables
        .iter()
        .filter(|(_, g)| g.binding.is_some())
        .filter_map(|(_, g)| {
            let ty = match m.types[g.ty].inner {
                naga::TypeInner::Array { base, .. } => base,
                _ => g.ty,
            };
            match m.types[ty].inner {
                naga::TypeInner::Struct { .. } => m.types[ty].name.clone(),
                _ => None,
            }
        })
        .collect();
    bound.sort();
    bound.dedup();
    assert_eq!(bound, ["Metrics", "Params", "Scenario"]);
}

#[test]
fn metrics_and_params_structs_match_rust() {
    let m = parse(SHADER, "evaluate.wgsl");
    type M = StepMetrics;
    check(
        &m,
        "Metrics",
        size_of::<M>(),
        &[
            ("cost", offset_of!(M, cost)),
            ("iae", offset_of!(M, iae)),
            ("ise", offset_of!(M, ise)),
            ("itae", offset_of!(M, itae)),
            ("j_error", offset_of!(M, j_error)),
            ("j_effort", offset_of!(M, j_effort)),
            ("j_penalty", offset_of!(M, j_penalty)),
            ("j_rise", offset_of!(M, j_rise)),
            ("overshoot", offset_of!(M, overshoot)),
            ("peak", offset_of!(M, peak)),
            ("tu_sample", offset_of!(M, tu_sample)),
            ("rise_start", offset_of!(M, rise_start)),
            ("rise_end", offset_of!(M, rise_end)),
            ("settling_sample", offset_of!(M, settling_sample)),
            ("max_power", offset_of!(M, max_power)),
            ("_pad1", offset_of!(M, _pad)),
        ],
    );
    type D = DispatchParams;
    check(
        &m,
        "Params",
        size_of::<D>(),
        &[
            ("count", offset_of!(D, count)),
            ("stride", offset_of!(D, stride)),
            ("n_scenarios", offset_of!(D, n_scenarios)),
            ("reduction", offset_of!(D, reduction)),
        ],
    );
}

/// The constants the host and the kernels share have one value on both sides.
#[test]
fn shared_constants_agree() {
    use ibl_gpu::eval::gpu::evaluator::{SHORT_RING, WORKGROUP};
    use ibl_gpu::sim::layout;
    let m = parse(SHADER, "evaluate.wgsl");
    let value = |name: &str| u32_const(&m, name);
    assert_eq!(value("FLAG_LIU"), layout::FLAG_LIU);
    assert_eq!(value("FLAG_LEAN"), layout::FLAG_LEAN);
    assert_eq!(value("FLAG_CASCADE"), layout::FLAG_CASCADE);
    assert_eq!(value("FLAG_DELAY_STATE"), layout::FLAG_DELAY_STATE);
    assert_eq!(value("ACTUATOR_MR_DAMPER"), layout::ACTUATOR_MR_DAMPER);
    assert_eq!(value("AW_NONE"), layout::AW_NONE);
    assert_eq!(value("AW_CLAMPING"), layout::AW_CLAMPING);
    assert_eq!(value("COST_PAPER"), layout::COST_PAPER);
    assert_eq!(value("COST_PAPER_NEG_ERROR"), layout::COST_PAPER_NEG_ERROR);
    assert_eq!(value("COST_IAE"), layout::COST_IAE);
    assert_eq!(value("COST_ISE"), layout::COST_ISE);
    assert_eq!(value("COST_ITAE"), layout::COST_ITAE);
    assert_eq!(value("REDUCE_MEAN"), layout::REDUCE_MEAN);
    assert_eq!(value("REDUCE_MAX"), layout::REDUCE_MAX);
    assert_eq!(value("REDUCE_WEIGHTED_SUM"), layout::REDUCE_WEIGHTED_SUM);
    assert_eq!(value("NEVER"), layout::NEVER);
    assert_eq!(value("SHORT_RING"), SHORT_RING);
    let wg = m
        .entry_points
        .iter()
        .map(|e| e.workgroup_size[0])
        .collect::<Vec<_>>();
    assert!(wg.iter().all(|&w| w == WORKGROUP), "workgroup sizes {wg:?}");
}

/// shaders/ga.wgsl: its four structs have the Rust layouts, its codes and sizes the host's.
#[test]
fn ga_structs_and_codes_match_rust() {
    use ibl_gpu::ga::device::{CONTENDER_WORD, SORT_BLOCK, STATS_WG, TABLE_POINTS, gpu};
    use ibl_gpu::sim::layout::{self, GaParams, GaPartial, GaRecord, GaState};
    let m = parse(gpu::SHADER, "ga.wgsl");
    type P = GaParams;
    check(
        &m,
        "GaParams",
        size_of::<P>(),
        &[
            ("n", offset_of!(P, n)),
            ("stride", offset_of!(P, stride)),
            ("elite", offset_of!(P, elite)),
            ("index_bytes", offset_of!(P, index_bytes)),
            ("seed_lo", offset_of!(P, seed_lo)),
            ("seed_hi", offset_of!(P, seed_hi)),
            ("tournament", offset_of!(P, tournament)),
            ("flags", offset_of!(P, flags)),
            ("pc24", offset_of!(P, pc24)),
            ("pm24", offset_of!(P, pm24)),
            ("stall", offset_of!(P, stall)),
            ("max_generations", offset_of!(P, max_generations)),
            ("target_cost", offset_of!(P, target_cost)),
            ("alpha", offset_of!(P, alpha)),
            ("blend_span", offset_of!(P, blend_span)),
            ("sigma", offset_of!(P, sigma)),
            ("sigma_end", offset_of!(P, sigma_end)),
            ("sigma_ratio", offset_of!(P, sigma_ratio)),
            ("sigma_span", offset_of!(P, sigma_span)),
            ("_pad", offset_of!(P, _pad)),
            ("lo", offset_of!(P, lo)),
            ("hi", offset_of!(P, hi)),
            ("width", offset_of!(P, width)),
        ],
    );
    type S = GaState;
    check(
        &m,
        "GaState",
        size_of::<S>(),
        &[
            ("generation", offset_of!(S, generation)),
            ("stopped", offset_of!(S, stopped)),
            ("since_best", offset_of!(S, since_best)),
            ("best_set", offset_of!(S, best_set)),
            ("best_cost", offset_of!(S, best_cost)),
            ("best_kp", offset_of!(S, best_kp)),
            ("best_kd", offset_of!(S, best_kd)),
            ("best_ki", offset_of!(S, best_ki)),
            ("sigma", offset_of!(S, sigma)),
            ("need", offset_of!(S, need)),
            ("prefix_hi", offset_of!(S, prefix_hi)),
            ("prefix_lo", offset_of!(S, prefix_lo)),
            ("digit_round", offset_of!(S, digit_round)),
            ("_pad", offset_of!(S, _pad)),
        ],
    );
    type R = GaRecord;
    check(
        &m,
        "GaRecord",
        size_of::<R>(),
        &[
            ("best", offset_of!(R, best)),
            ("sum", offset_of!(R, sum)),
            ("finite", offset_of!(R, finite)),
            ("best_so_far", offset_of!(R, best_so_far)),
        ],
    );
    type Q = GaPartial;
    check(
        &m,
        "GaPartial",
        size_of::<Q>(),
        &[
            ("sum", offset_of!(Q, sum)),
            ("finite", offset_of!(Q, finite)),
            ("key_hi", offset_of!(Q, key_hi)),
            ("key_lo", offset_of!(Q, key_lo)),
        ],
    );
    let value = |name: &str| u32_const(&m, name);
    for (name, v) in [
        ("GA_SBX", layout::GA_SBX),
        ("GA_POLYNOMIAL", layout::GA_POLYNOMIAL),
        ("GA_REFLECT", layout::GA_REFLECT),
        ("GA_TARGET", layout::GA_TARGET),
        ("GA_STALL", layout::GA_STALL),
        ("GA_PAPER_PRE", layout::GA_PAPER_PRE),
        ("GA_STOP_GENERATIONS", layout::GA_STOP_GENERATIONS),
        ("GA_STOP_TARGET", layout::GA_STOP_TARGET),
        ("GA_STOP_STALL", layout::GA_STOP_STALL),
        ("TABLE_POINTS", TABLE_POINTS as u32),
        ("T_SBX", TABLE_POINTS as u32 + 1),
        ("T_POLY", 2 * (TABLE_POINTS as u32 + 1)),
        ("CONTENDER_WORD", CONTENDER_WORD),
        ("STATS_WG", STATS_WG as u32),
        ("SORT_BLOCK", SORT_BLOCK as u32),
    ] {
        assert_eq!(value(name), v, "{name}");
    }
    let on_disk = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders/ga.wgsl"),
    )
    .unwrap();
    assert_eq!(on_disk, gpu::SHADER);
}

/// shaders/margins.wgsl: its structs have the Rust layouts of `freq::batch` and `freq::gpu`, and
/// its flags, scan constants and workgroup size are the CPU twin's.
#[test]
fn margin_structs_and_constants_match_rust() {
    use ibl_gpu::freq::batch::{self, Header, MarginOut};
    use ibl_gpu::freq::gpu::{self, Params};
    use ibl_gpu::freq::routh;
    let m = parse(gpu::SHADER, "margins.wgsl");
    check(
        &m,
        "Header",
        size_of::<Header>(),
        &[
            ("offset", offset_of!(Header, offset)),
            ("points", offset_of!(Header, points)),
            ("stride", offset_of!(Header, stride)),
            ("coarse", offset_of!(Header, coarse)),
            ("integrators", offset_of!(Header, integrators)),
            ("unstable", offset_of!(Header, unstable)),
            ("g1", offset_of!(Header, g1)),
            ("ts", offset_of!(Header, ts)),
            ("e1_re", offset_of!(Header, e1_re)),
            ("e1_im", offset_of!(Header, e1_im)),
            ("tail", offset_of!(Header, tail)),
            ("prefix", offset_of!(Header, prefix)),
            ("degree", offset_of!(Header, degree)),
        ],
    );
    check(
        &m,
        "MarginOut",
        size_of::<MarginOut>(),
        &[
            ("ms", offset_of!(MarginOut, ms)),
            ("stable", offset_of!(MarginOut, stable)),
            ("half_turns", offset_of!(MarginOut, half_turns)),
            ("expected", offset_of!(MarginOut, expected)),
            ("pm_deg", offset_of!(MarginOut, pm_deg)),
            ("gm", offset_of!(MarginOut, gm)),
        ],
    );
    check(
        &m,
        "Params",
        size_of::<Params>(),
        &[
            ("count", offset_of!(Params, count)),
            ("stride", offset_of!(Params, stride)),
            ("n_scenarios", offset_of!(Params, n_scenarios)),
            ("flags", offset_of!(Params, flags)),
        ],
    );
    for (name, v) in [
        ("FLAG_MS", batch::FLAG_MS),
        ("FLAG_PM", batch::FLAG_PM),
        ("FLAG_GM", batch::FLAG_GM),
        ("FLAG_LEAN", batch::FLAG_LEAN),
        ("FLAG_SKIP", batch::FLAG_SKIP),
        ("CUT_EVERY", batch::CUT_EVERY as u32),
        ("SPAN", batch::SPAN as u32),
        ("POLY_ROW", routh::POLY_ROW as u32),
        ("HALF", (routh::POLY_MAX / 2 + 1) as u32),
    ] {
        assert_eq!(u32_const(&m, name), v, "{name}");
    }
    assert_eq!(f32_const(&m, "CUT_MARGIN"), batch::CUT_MARGIN);
    assert_eq!(f32_const(&m, "SPAN_ROUNDING"), batch::SPAN_ROUNDING);
    assert!(
        m.entry_points
            .iter()
            .all(|e| e.workgroup_size[0] == gpu::WORKGROUP)
    );
}
