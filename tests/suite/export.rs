//! The exported controller against the simulated one: the C source compiled with the system C
//! compiler and driven by a simulated r and y, and the transfer functions against the control
//! law's own state-space response and the frequency domain's C(z).

use std::path::Path;
use std::process::Command;

use nalgebra::{Complex, DMatrix, DVector};

use ibl_gpu::control::controller::{AntiWindup, Controller, DerivativeOn, Gains, LoopOrder};
use ibl_gpu::export::Target;
use ibl_gpu::export::c::{CType, generate};
use ibl_gpu::export::tf::{eval, transfer};
use ibl_gpu::freq::LoopModel;
use ibl_gpu::plant::discretise::DelayMode;
use ibl_gpu::sim::scenario::Scenario;
use ibl_gpu::sim::sim64;

use super::util::scenario_with;

/// Every option combination the C code must reproduce: loop order, derivative source, filter on
/// and off, each anti-windup; asymmetric limits the paper's step drives the command into.
fn combinations() -> Vec<Controller> {
    let mut v = Vec::new();
    for loop_order in [LoopOrder::Textbook, LoopOrder::Liu] {
        for derivative_on in [DerivativeOn::Error, DerivativeOn::Measurement] {
            for filter_tf in [0.0, 0.05] {
                for anti_windup in [
                    AntiWindup::None,
                    AntiWindup::Clamping,
                    AntiWindup::BackCalculation,
                ] {
                    v.push(Controller {
                        u_min: -1.5,
                        u_max: 2.5,
                        loop_order,
                        derivative_on,
                        filter_tf,
                        anti_windup,
                        back_calc_gain: 2.0,
                        ..Controller::default()
                    });
                }
            }
        }
    }
    v
}

/// The C compiler, or None with a notice (CI installs one).
fn compiler() -> Option<String> {
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    match Command::new(&cc).arg("--version").output() {
        Ok(o) if o.status.success() => Some(cc),
        _ => {
            eprintln!("skipping the C export test: no C compiler '{cc}' (set CC)");
            None
        }
    }
}

/// Compiles the exports of every target in `targets` (in `ty`) into one program, each renamed
/// by macros, with a driver that reads r and each target's y from a file and prints each
/// target's u on a line: one compiler run covers every combination.
fn run_c(
    cc: &str,
    dir: &Path,
    targets: &[Target],
    ty: CType,
    r: &[f64],
    ys: &[Vec<f64>],
) -> Vec<Vec<f64>> {
    std::fs::create_dir_all(dir).unwrap();
    let (nv, n) = (targets.len(), r.len());
    let mut main = String::from("#include <stdio.h>\n#include <stdlib.h>\n");
    for (i, t) in targets.iter().enumerate() {
        let src = generate(t, ty, &["test".into()]);
        let sub = dir.join(format!("v{i}"));
        std::fs::create_dir_all(&sub).unwrap();
        std::fs::write(sub.join("ibl_pid.h"), &src.header).unwrap();
        std::fs::write(sub.join("ibl_pid.c"), &src.source).unwrap();
        main.push_str(&format!(
            "#define ibl_pid ibl_pid_v{i}\n#define ibl_pid_init ibl_pid_init_v{i}\n\
             #define ibl_pid_step ibl_pid_step_v{i}\n#undef IBL_PID_H\n#include \"v{i}/ibl_pid.c\"\n\
             #undef ibl_pid\n#undef ibl_pid_init\n#undef ibl_pid_step\n"
        ));
    }
    main.push_str(&format!(
        "int main(int argc, char **argv)\n{{\n    double *r = malloc(sizeof(double) * {n});\n\
         double *y = malloc(sizeof(double) * {n} * {nv});\n    int k, v;\n\
         FILE *f = fopen(argv[argc - 1], \"r\");\n\
         if (!f || !r || !y) return 1;\n\
         for (k = 0; k < {n}; k++) {{\n\
         if (fscanf(f, \"%lf\", &r[k]) != 1) return 2;\n\
         for (v = 0; v < {nv}; v++) if (fscanf(f, \"%lf\", &y[v * {n} + k]) != 1) return 2;\n\
         }}\n    fclose(f);\n"
    ));
    for i in 0..nv {
        main.push_str(&format!(
            "    {{\n        struct ibl_pid_v{i} c;\n        ibl_pid_init_v{i}(&c);\n\
             for (k = 0; k < {n}; k++) printf(\"%.17g \", (double)ibl_pid_step_v{i}(&c, r[k], y[{i} * {n} + k]));\n\
             printf(\"\\n\");\n    }}\n"
        ));
    }
    main.push_str("    free(r);\n    free(y);\n    return 0;\n}\n");
    std::fs::write(dir.join("main.c"), &main).unwrap();
    let exe = dir.join("pid");
    let out = Command::new(cc)
        .args([
            "-std=c99",
            "-pedantic",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-O1",
            "-o",
        ])
        .arg(&exe)
        .arg(dir.join("main.c"))
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "cc failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut input = String::new();
    for k in 0..n {
        input.push_str(&format!("{:?}", r[k]));
        for y in ys {
            input.push_str(&format!(" {:?}", y[k]));
        }
        input.push('\n');
    }
    let input_path = dir.join("input.txt");
    std::fs::write(&input_path, input).unwrap();
    let out = Command::new(&exe).arg(&input_path).output().unwrap();
    assert!(out.status.success(), "driver failed");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| l.split_whitespace().map(|x| x.parse().unwrap()).collect())
        .collect()
}

/// The control law of docs/model.md section 3 in f64, with v (before the limits) per sample:
/// the margins of each clamp decision come from it.
fn law(c: &Controller, g: Gains, ts: f64, r: &[f64], y: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut s_prev, mut deriv, mut integ, mut u_prev) = (0.0, 0.0, 0.0, 0.0);
    let (mut u, mut v_all, mut e_all) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..r.len() {
        let e = r[k] - y[k];
        let s = c.beta() * r[k] - y[k];
        deriv = (c.filter_tf * deriv + g.kd * (s - s_prev)) / (c.filter_tf + ts);
        s_prev = s;
        let integ_new = integ + g.ki * e * ts;
        let v = g.kp * e + deriv + integ_new;
        let u_c = v.clamp(c.u_min, c.u_max);
        integ = match c.anti_windup {
            AntiWindup::None => integ_new,
            AntiWindup::Clamping => {
                if (v > c.u_max && e > 0.0) || (v < c.u_min && e < 0.0) {
                    integ
                } else {
                    integ_new
                }
            }
            AntiWindup::BackCalculation => integ_new + c.back_calc_gain * ts * (u_c - v),
        };
        u.push(if c.loop_order == LoopOrder::Liu {
            u_prev
        } else {
            u_c
        });
        u_prev = u_c;
        v_all.push(v);
        e_all.push(e);
    }
    (u, v_all, e_all)
}

/// max |a - b| over the peak |b|.
fn worst(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let peak = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / peak
}

/// The exported C against the simulator over the paper's step at `ts` (10 s): the relative
/// error of u per arithmetic, worst over `controllers`.
fn c_against_sim(
    cc: &str,
    root: &Path,
    controllers: &[Controller],
    ts: f64,
    float_bound: f64,
) -> [f64; 2] {
    let g = Gains::PAPER;
    let horizon = (10.0 / ts).round() as usize;
    let mut worst_of = [0.0f64; 2];
    let runs: Vec<sim64::Trace> = controllers
        .iter()
        .map(|c| sim64::simulate(&scenario_with(DelayMode::Exact, *c, ts, horizon), g))
        .collect();
    for (c, tr) in controllers.iter().zip(&runs) {
        let (u, v, e) = law(c, g, ts, &tr.r, &tr.y);
        // The replica is the simulator's law: the same u, bit for bit.
        assert_eq!(u, tr.u, "{c:?}");
        // The limits themselves are continuous in v (a v within rounding of a limit changes u
        // by at most that rounding), and so is back-calculation. The one decision with a lasting
        // effect is the clamping integrator's hold: float rounding could flip it where v lies
        // within float's error of a limit, or e within rounding of zero while v is beyond one.
        // The test asserts that no sample comes that near (v: the float bound asserted below,
        // times the peak; e: 1e-6 deg, far above float's rounding of r - y), so only rounding,
        // never a flipped decision, is compared; the options and limits are chosen so.
        let peak = tr.u.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if c.anti_windup == AntiWindup::Clamping {
            for k in 0..v.len() {
                let margin = (v[k] - c.u_max).abs().min((v[k] - c.u_min).abs());
                assert!(
                    margin > float_bound * peak,
                    "{c:?} at Ts {ts}: v[{k}] = {} at a limit",
                    v[k]
                );
                if v[k] > c.u_max || v[k] < c.u_min {
                    assert!(e[k].abs() > 1e-6, "{c:?}: e[{k}] = {} at the switch", e[k]);
                }
            }
        }
    }
    let targets: Vec<Target> = controllers
        .iter()
        .map(|c| Target::new(g, *c, ts, 0.1).unwrap())
        .collect();
    let ys: Vec<Vec<f64>> = runs.iter().map(|t| t.y.clone()).collect();
    for (j, ty) in [CType::Float, CType::Double].into_iter().enumerate() {
        let dir = root.join(format!("{ts}-{}", ty.name()));
        let u_c = run_c(cc, &dir, &targets, ty, &runs[0].r, &ys);
        assert_eq!(u_c.len(), controllers.len());
        for (u, tr) in u_c.iter().zip(&runs) {
            worst_of[j] = worst_of[j].max(worst(u, &tr.u));
        }
    }
    worst_of
}

#[test]
fn exported_c_reproduces_the_simulated_command() {
    let Some(cc) = compiler() else { return };
    let dir = tempfile::tempdir().unwrap();
    let all = combinations();
    // The paper's Ts and step, every combination.
    let [float, double] = c_against_sim(&cc, dir.path(), &all, 0.1, 1e-5);
    eprintln!("exported C vs sim64 at Ts 0.1: float {float:.2e}, double {double:.2e} of peak u");
    assert!(float < 1e-5, "float {float}");
    assert!(double < 1e-12, "double {double}");
    // Smaller Ts, where float's rounding of y times kd/Ts grows (docs/export.md states the
    // bounds seen: float 1.2e-6, 1.2e-5, 1.2e-4 of the peak at Ts 0.1, 0.01, 0.001; double 0).
    let some = all.clone();
    for (ts, float_bound) in [(0.01, 2e-5), (0.001, 2e-4)] {
        let [float, double] = c_against_sim(&cc, dir.path(), &some, ts, float_bound);
        eprintln!("exported C vs sim64 at Ts {ts}: float {float:.2e}, double {double:.2e}");
        assert!(float < float_bound, "float at Ts {ts}: {float}");
        assert!(double < 1e-12, "double at Ts {ts}: {double}");
    }
}

/// The control law without limits as a state-space system from (r, y) to u, by probing the
/// law's update with unit vectors: state (s_prev, deriv, integ, u_prev).
fn law_state_space(
    c: &Controller,
    g: Gains,
    ts: f64,
) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let step = |x: &[f64; 4], r: f64, y: f64| -> ([f64; 4], f64) {
        let [s_prev, deriv, integ, u_prev] = *x;
        let e = r - y;
        let s = c.beta() * r - y;
        let deriv = (c.filter_tf * deriv + g.kd * (s - s_prev)) / (c.filter_tf + ts);
        let integ = integ + g.ki * e * ts;
        let v = g.kp * e + deriv + integ;
        let u = if c.loop_order == LoopOrder::Liu {
            u_prev
        } else {
            v
        };
        ([s, deriv, integ, v], u)
    };
    let mut a = DMatrix::zeros(4, 4);
    let mut cm = DMatrix::zeros(1, 4);
    for j in 0..4 {
        let mut x = [0.0; 4];
        x[j] = 1.0;
        let (xn, u) = step(&x, 0.0, 0.0);
        for i in 0..4 {
            a[(i, j)] = xn[i];
        }
        cm[(0, j)] = u;
    }
    let mut b = DMatrix::zeros(4, 2);
    let mut d = DMatrix::zeros(1, 2);
    for (j, (r, y)) in [(1.0, 0.0), (0.0, 1.0)].into_iter().enumerate() {
        let (xn, u) = step(&[0.0; 4], r, y);
        for i in 0..4 {
            b[(i, j)] = xn[i];
        }
        d[(0, j)] = u;
    }
    (a, b, cm, d)
}

fn response(
    ss: &(DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>),
    z: Complex<f64>,
    input: usize,
) -> Complex<f64> {
    let (a, b, c, d) = ss;
    let n = a.nrows();
    let m = DMatrix::<Complex<f64>>::identity(n, n) * z - a.map(|x| Complex::new(x, 0.0));
    let bj = DVector::from_iterator(n, (0..n).map(|i| Complex::new(b[(i, input)], 0.0)));
    let x = m.lu().solve(&bj).unwrap();
    let cx: Complex<f64> = (0..n).map(|i| x[i] * c[(0, i)]).sum();
    cx + d[(0, input)]
}

#[test]
fn transfer_functions_are_the_control_law_and_the_margins_controller() {
    let mut checked = 0;
    for mut c in combinations()
        .into_iter()
        .filter(|c| c.anti_windup == AntiWindup::None)
    {
        for (g, ts) in [
            (Gains::PAPER, 0.1),
            (Gains::new(1.3, 0.4, 0.0), 0.01),
            (Gains::new(0.8, 0.0, 0.2), 0.001),
        ] {
            c.u_min = -1e300;
            c.u_max = 1e300;
            let t = Target::new(g, c, ts, 0.1).unwrap();
            let tf = transfer(&t);
            let ss = law_state_space(&c, g, ts);
            let sc: Scenario = scenario_with(DelayMode::Exact, c, ts, 10);
            let model = LoopModel::sampled(&sc);
            // Away from z = 1, where the integrator's pole makes C infinite.
            for i in 1..=40 {
                let w = std::f64::consts::PI / ts * i as f64 / 40.0;
                let z = Complex::from_polar(1.0, w * ts);
                let c_z = eval(&tf.c.z.num, z) / eval(&tf.c.z.den, z);
                // The z^-1 form is the same lists in powers of z^-1.
                let zi = z.inv();
                let rev = |v: &[f64]| v.iter().rev().copied().collect::<Vec<f64>>();
                let c_zinv = eval(&rev(&tf.c.z_inv.num), zi) / eval(&rev(&tf.c.z_inv.den), zi);
                // u = C_r r - C_y y: the law's y-to-u response is -C_y.
                let law_y = -response(&ss, z, 1);
                let law_r = response(&ss, z, 0);
                let freq = model.controller(g, w);
                let freq_r = model.reference_controller(g, w);
                let scale = c_z.norm();
                for (what, got) in [("z^-1 form", c_zinv), ("law", law_y), ("freq", freq)] {
                    assert!(
                        (got - c_z).norm() < 1e-12 * scale,
                        "{what} {c:?} {g:?} {ts} w {w}: {got} vs {c_z}"
                    );
                }
                let c_r = match &tf.c_r {
                    Some(r) => eval(&r.z.num, z) / eval(&r.z.den, z),
                    None => c_z,
                };
                for (what, got) in [("law r", law_r), ("freq r", freq_r)] {
                    assert!(
                        (got - c_r).norm() < 1e-12 * c_r.norm(),
                        "{what} {c:?}: {got} vs {c_r}"
                    );
                }
                checked += 1;
            }
            // The difference equation in time: its recursion on a signal gives the law's u.
            let n = 200;
            let r: Vec<f64> = (0..n).map(|k| (0.37 * k as f64).sin() + 1.0).collect();
            let y: Vec<f64> = (0..n).map(|k| 0.5 * (0.11 * k as f64).cos()).collect();
            let (u_law, _, _) = law(&c, g, ts, &r, &y);
            let b_y = &tf.c.z_inv.num;
            let b_r = tf.c_r.as_ref().map_or(b_y, |d| &d.z_inv.num);
            let a = &tf.c.z_inv.den;
            let mut u = vec![0.0; n];
            for k in 0..n {
                let at = |v: &[f64], j: usize| if k >= j { v[k - j] } else { 0.0 };
                let mut acc = 0.0;
                for (j, bj) in b_r.iter().enumerate() {
                    acc += bj * at(&r, j);
                }
                for (j, bj) in b_y.iter().enumerate() {
                    acc -= bj * at(&y, j);
                }
                for (j, aj) in a.iter().enumerate().skip(1) {
                    acc -= aj * at(&u, j);
                }
                u[k] = acc;
            }
            let err = worst(&u, &u_law);
            assert!(err < 1e-9, "difference equation {c:?} {g:?} {ts}: {err}");
        }
    }
    assert!(checked > 0);
}

#[test]
fn export_writes_c_tf_and_json_through_the_binary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c");
    let (code, _, err) = super::util::run_cli(&[
        "export",
        "--out",
        out.to_str().unwrap(),
        "--ts",
        "0.01",
        "--c-type",
        "double",
        "--anti-windup",
        "clamping",
    ]);
    assert_eq!(code, 0, "{err}");
    let src = std::fs::read_to_string(out.join("ibl_pid.c")).unwrap();
    assert!(src.contains("double ibl_pid_step(struct ibl_pid *c, double r, double y)"));
    assert!(
        src.contains("tuned at 0.1 s"),
        "the re-discretisation is stated"
    );
    assert!(err.contains("Ts = 0.01"), "{err}");
    let (code, text, err) =
        super::util::run_cli(&["export", "--format", "json", "--derivative", "measurement"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(v["transfer"]["c_r"]["z"]["num"].is_array());
    assert_eq!(v["schema_version"], 2);
    let (code, text, _) = super::util::run_cli(&["export", "--format", "tf"]);
    assert_eq!(code, 0);
    assert!(text.contains("C = tf(["), "{text}");
}
