//! The controller as C99 source: `ibl_pid.h` and `ibl_pid.c`, no allocation, no globals, the
//! gains and constants written in as literals. `ibl_pid_step` is the control law of
//! docs/model.md section 3 operation for operation as `sim64` evaluates it (the same
//! association and order, no fused multiply-adds where the compiler keeps ISO C's default), so in
//! double it gives the simulator's u to rounding, and in float to float's rounding.

use crate::control::controller::{AntiWindup, DerivativeOn, LoopOrder};
use crate::export::Target;

/// The arithmetic of the generated code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum CType {
    /// 32-bit float: a microcontroller's FPU; enough at the paper's Ts.
    #[default]
    Float,
    /// 64-bit double, for small Ts where float rounding of y times kd/Ts grows.
    Double,
}

impl CType {
    pub fn name(self) -> &'static str {
        match self {
            CType::Float => "float",
            CType::Double => "double",
        }
    }

    /// `x` as a literal of this type that the compiler reads back to the nearest value of the
    /// type (the shortest round-trip decimal of the f32 or f64).
    pub fn literal(self, x: f64) -> String {
        match self {
            CType::Float => format!("{:?}f", x as f32),
            CType::Double => format!("{x:?}"),
        }
    }
}

/// The two files, header and source.
#[derive(Debug, Clone, PartialEq)]
pub struct Source {
    pub header: String,
    pub source: String,
}

/// The generated files for `t` in `ty`; `provenance` lines go into the header comment (version,
/// configuration, what the gains came from).
pub fn generate(t: &Target, ty: CType, provenance: &[String]) -> Source {
    let c = &t.controller;
    let g = t.gains;
    let r = ty.name();
    let lit = |x: f64| ty.literal(x);
    let mut about = vec![
        format!(
            "PID controller of the knee, as ibl-gpu {} simulates it (docs/model.md section 3).",
            crate::VERSION
        ),
        format!(
            "gains kp = {:?}, kd = {:?}, ki = {:?} (parallel form, N m per deg, N m s per deg, N m per deg s)",
            g.kp, g.kd, g.ki
        ),
        format!(
            "sample time Ts = {:?} s{}",
            t.ts,
            if t.resampled() {
                format!(
                    " (tuned at {:?} s; the continuous gains are kept and the law re-evaluated at this Ts)",
                    t.tuned_ts
                )
            } else {
                String::new()
            }
        ),
        format!(
            "loop order {}, derivative on the {}, filter Tf = {:?} s, limits [{:?}, {:?}] N m, anti-windup {}{}",
            c.loop_order.name(),
            match c.derivative_on {
                DerivativeOn::Error => "error",
                DerivativeOn::Measurement => "measurement",
            },
            c.filter_tf,
            c.u_min,
            c.u_max,
            match c.anti_windup {
                AntiWindup::None => "none",
                AntiWindup::Clamping => "clamping",
                AntiWindup::BackCalculation => "back-calculation",
            },
            if c.anti_windup == AntiWindup::BackCalculation {
                format!(" (Kb = {:?} 1/s)", c.back_calc_gain)
            } else {
                String::new()
            }
        ),
        format!("arithmetic: {r}"),
        "Call ibl_pid_step once per sample with the setpoint r and the measured knee angle y (deg);".into(),
        "it returns the torque command u in N m. The actuator (ideal or MR damper) is the plant's.".into(),
    ];
    about.extend(provenance.iter().cloned());
    let comment: String = about
        .iter()
        .map(|l| format!(" * {}\n", l.replace("*/", "* /")))
        .collect();
    let liu = c.loop_order == LoopOrder::Liu;
    let lines = |v: &[String]| v.iter().map(|l| format!("{l}\n")).collect::<String>();
    let header = format!(
        "/*\n{comment} */\n{}",
        lines(&[
            "#ifndef IBL_PID_H".into(),
            "#define IBL_PID_H".into(),
            String::new(),
            "/* The controller's state; ibl_pid_init sets it to rest (all signals zero before t = 0). */".into(),
            "struct ibl_pid {".into(),
            format!("    {r} s_prev; /* beta r - y of the previous sample */"),
            format!("    {r} deriv;  /* the (filtered) derivative term, N m */"),
            format!("    {r} integ;  /* the integral term ki sum(e Ts), N m */"),
            format!("    {r} u_prev; /* the command computed at the previous sample (Liu order) */"),
            "};".into(),
            String::new(),
            "void ibl_pid_init(struct ibl_pid *c);".into(),
            format!("{r} ibl_pid_step(struct ibl_pid *c, {r} r, {r} y);"),
            String::new(),
            "#endif /* IBL_PID_H */".into(),
        ])
    );
    let s_expr = match c.derivative_on {
        DerivativeOn::Error => "r - y",
        DerivativeOn::Measurement => "-y",
    };
    let (umin, umax) = (lit(c.u_min), lit(c.u_max));
    let (tf, kd, ts, ki, kp) = (lit(c.filter_tf), lit(g.kd), lit(t.ts), lit(g.ki), lit(g.kp));
    let mut body: Vec<String> = vec![
        "#include \"ibl_pid.h\"".into(),
        String::new(),
        "void ibl_pid_init(struct ibl_pid *c)".into(),
        "{".into(),
        "    c->s_prev = 0;".into(),
        "    c->deriv = 0;".into(),
        "    c->integ = 0;".into(),
        "    c->u_prev = 0;".into(),
        "}".into(),
        String::new(),
        format!("{r} ibl_pid_step(struct ibl_pid *c, {r} r, {r} y)"),
        "{".into(),
        format!("    const {r} e = r - y;"),
        format!("    const {r} s = {s_expr};"),
        "    /* backward-Euler kd s/(Tf s + 1); with Tf = 0 exactly kd (s[k] - s[k-1]) / Ts */"
            .into(),
        format!("    c->deriv = ({tf} * c->deriv + {kd} * (s - c->s_prev)) / ({tf} + {ts});"),
        "    c->s_prev = s;".into(),
        "    {".into(),
        format!("        const {r} integ_new = c->integ + {ki} * e * {ts};"),
        format!("        const {r} v = {kp} * e + c->deriv + integ_new;"),
        format!("        const {r} u_c = v < {umin} ? {umin} : (v > {umax} ? {umax} : v);"),
    ];
    match c.anti_windup {
        AntiWindup::None => body.push("        c->integ = integ_new;".into()),
        AntiWindup::Clamping => body.extend([
            "        /* clamping: hold the integral while the output is limited and e pushes it further out */".into(),
            format!("        if (!((v > {umax} && e > 0) || (v < {umin} && e < 0))) {{"),
            "            c->integ = integ_new;".into(),
            "        }".into(),
        ]),
        AntiWindup::BackCalculation => body.extend([
            "        /* back-calculation: Kb (u - v) fed into the integral */".into(),
            format!(
                "        c->integ = integ_new + {} * {ts} * (u_c - v);",
                lit(c.back_calc_gain)
            ),
        ]),
    }
    if liu {
        body.extend([
            "        {".into(),
            format!("            const {r} u = c->u_prev; /* Liu order: the command computed one sample ago */"),
            "            c->u_prev = u_c;".into(),
            "            return u;".into(),
            "        }".into(),
        ]);
    } else {
        body.extend([
            "        c->u_prev = u_c;".into(),
            "        return u_c;".into(),
        ]);
    }
    body.extend(["    }".into(), "}".into()]);
    let source = format!("/*\n{comment} */\n{}", lines(&body));
    Source { header, source }
}
