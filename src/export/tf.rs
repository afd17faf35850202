//! The controller as transfer functions at the target's Ts (docs/model.md sections 3 and 8):
//!
//! ```text
//! C(z) = kp + ki Ts z/(z - 1) + kd (z - 1)/((Tf + Ts) z - Tf)      (times z^-1, Liu order)
//! ```
//!
//! over the common denominator (z - 1)((Tf + Ts) z - Tf), made monic; the (z - 1) cancels when
//! ki = 0 and is then dropped. With the derivative on the measurement the controller has two
//! degrees of freedom, u = C_r r - C_y y: C_y is C, C_r is C without the derivative. Both share
//! the denominator, which gives one difference equation. Limits and anti-windup are not linear
//! and are not part of these.

use serde::Serialize;

use crate::control::controller::LoopOrder;
use crate::export::Target;

/// A rational function in descending powers (of z, or of s), with the z^-1 (filter) form.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rational {
    /// Descending powers, as MATLAB's `tf(num, den, Ts)` and python-control's `tf` take them.
    pub num: Vec<f64>,
    pub den: Vec<f64>,
}

/// One discrete transfer function in both forms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Discrete {
    /// Descending powers of z; `num` has as many entries as `den` (leading zeros kept), so the
    /// same lists read b0 + b1 z^-1 + ... over 1 + a1 z^-1 + ...
    pub z: Rational,
    /// b0 + b1 z^-1 + ... and 1 + a1 z^-1 + ... (filter form, as MATLAB's `filter(b, a, x)`).
    pub z_inv: Rational,
}

/// The export in the frequency domain.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Transfer {
    pub ts: f64,
    /// C(z) = C_y(z): from the error (derivative on the error) or from -y to u.
    pub c: Discrete,
    /// C_r(z), the reference path; present with the derivative on the measurement.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub c_r: Option<Discrete>,
    /// The difference equation, as text.
    pub difference_equation: String,
    /// C(s) = kp + ki/s + kd s/(Tf s + 1), the continuous controller written down.
    pub c_s: Rational,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub c_r_s: Option<Rational>,
    /// The continuous view's dead time: one sample in the Liu order, else 0.
    pub c_s_delay_s: f64,
}

/// Numerator and denominator of C(z) (derivative weight `beta`), descending, not yet monic.
fn c_z(t: &Target, beta: f64) -> (Vec<f64>, Vec<f64>) {
    let g = t.gains;
    let (ts, tf) = (t.ts, t.controller.filter_tf);
    let a = tf + ts;
    let b = tf;
    let kd = g.kd * beta;
    let (mut num, mut den) = if g.ki == 0.0 {
        // kp + kd (z - 1)/(a z - b)
        (vec![g.kp * a + kd, -(g.kp * b + kd)], vec![a, -b])
    } else {
        // (z - 1)(a z - b) = a z^2 - (a + b) z + b
        (
            vec![
                g.kp * a + g.ki * ts * a + kd,
                -g.kp * (a + b) - g.ki * ts * b - 2.0 * kd,
                g.kp * b + kd,
            ],
            vec![a, -(a + b), b],
        )
    };
    if t.controller.loop_order == LoopOrder::Liu {
        den.push(0.0);
        num.insert(0, 0.0);
    }
    (num, den)
}

fn discrete(num: Vec<f64>, den: Vec<f64>) -> Discrete {
    let lead = den[0];
    // + 0.0 turns a -0 (from negating a zero Tf) into 0.
    let num: Vec<f64> = num.iter().map(|x| x / lead + 0.0).collect();
    let den: Vec<f64> = den.iter().map(|x| x / lead + 0.0).collect();
    Discrete {
        z: Rational {
            num: num.clone(),
            den: den.clone(),
        },
        z_inv: Rational { num, den },
    }
}

fn c_s(t: &Target, beta: f64) -> Rational {
    let g = t.gains;
    let tf = t.controller.filter_tf;
    let kd = g.kd * beta;
    if tf == 0.0 {
        Rational {
            num: vec![kd, g.kp, g.ki],
            den: vec![1.0, 0.0],
        }
    } else {
        Rational {
            num: vec![(g.kp * tf + kd) / tf, (g.kp + g.ki * tf) / tf, g.ki / tf],
            den: vec![1.0, 1.0 / tf, 0.0],
        }
    }
}

fn terms(coeffs: &[f64], signal: &str, negate: bool) -> Vec<String> {
    coeffs
        .iter()
        .enumerate()
        .filter(|(_, c)| **c != 0.0)
        .map(|(i, &c)| {
            let c = if negate { -c } else { c };
            let k = if i == 0 {
                "k".to_string()
            } else {
                format!("k-{i}")
            };
            format!("{c:+?} {signal}[{k}]")
        })
        .collect()
}

/// Both transfer functions, their difference equation and the continuous view of `t`.
pub fn transfer(t: &Target) -> Transfer {
    let beta = t.controller.beta();
    let (num, den) = c_z(t, 1.0);
    let c = discrete(num, den);
    let c_r = (beta != 1.0).then(|| {
        let (n, d) = c_z(t, beta);
        discrete(n, d)
    });
    let a = &c.z_inv.den;
    let mut rhs = Vec::new();
    match &c_r {
        None => rhs.extend(terms(&c.z_inv.num, "e", false)),
        Some(r) => {
            rhs.extend(terms(&r.z_inv.num, "r", false));
            rhs.extend(terms(&c.z_inv.num, "y", true));
        }
    }
    rhs.extend(terms(&a[1..], "u", true).into_iter().map(|s| {
        // The u terms are for u[k-1].. : shift the index the helper counted from k.
        shift_index(&s)
    }));
    let difference_equation = format!(
        "u[k] = {}   (e = r - y; before the limits; Ts = {} s)",
        rhs.join(" "),
        t.ts
    );
    Transfer {
        ts: t.ts,
        c,
        c_r,
        difference_equation,
        c_s: c_s(t, 1.0),
        c_r_s: (beta != 1.0).then(|| c_s(t, beta)),
        c_s_delay_s: if t.controller.loop_order == LoopOrder::Liu {
            t.ts
        } else {
            0.0
        },
    }
}

/// Shifts the index of a `u` term by one: the terms of `a[1..]` start at `u[k-1]`.
fn shift_index(s: &str) -> String {
    let Some(open) = s.rfind('[') else {
        return s.to_string();
    };
    let inner = &s[open + 1..s.len() - 1];
    let i = inner
        .strip_prefix("k-")
        .and_then(|n| n.parse::<usize>().ok())
        .unwrap_or(0);
    format!("{}[k-{}]", &s[..open], i + 1)
}

/// A polynomial in descending powers at `x`.
pub fn eval(coeffs: &[f64], x: nalgebra::Complex<f64>) -> nalgebra::Complex<f64> {
    coeffs
        .iter()
        .fold(nalgebra::Complex::new(0.0, 0.0), |acc, &c| acc * x + c)
}

/// MATLAB and python-control lines that build these transfer functions.
pub fn script(tr: &Transfer) -> String {
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:?}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut s = String::new();
    let mut one = |name: &str, d: &Discrete| {
        s.push_str(&format!(
            "% MATLAB:          {name} = tf([{}], [{}], {:?});\n",
            list(&d.z.num),
            list(&d.z.den),
            tr.ts
        ));
        s.push_str(&format!(
            "# python-control:  {name} = control.tf([{}], [{}], {:?})\n",
            list(&d.z.num),
            list(&d.z.den),
            tr.ts
        ));
        s.push_str(&format!(
            "% filter form:     b = [{}]; a = [{}];  u = filter(b, a, x)\n",
            list(&d.z_inv.num),
            list(&d.z_inv.den)
        ));
    };
    match &tr.c_r {
        None => one("C", &tr.c),
        Some(r) => {
            one("C_y", &tr.c);
            one("C_r", r);
        }
    }
    s.push_str(&format!(
        "% difference equation: {}\n",
        tr.difference_equation
    ));
    s.push_str(&format!(
        "% continuous view: C(s) = tf([{}], [{}]){}\n",
        list(&tr.c_s.num),
        list(&tr.c_s.den),
        if tr.c_s_delay_s > 0.0 {
            format!(" * exp(-{:?} s)", tr.c_s_delay_s)
        } else {
            String::new()
        }
    ));
    if let Some(r) = &tr.c_r_s {
        s.push_str(&format!(
            "% continuous view: C_r(s) = tf([{}], [{}])\n",
            list(&r.num),
            list(&r.den)
        ));
    }
    s
}
