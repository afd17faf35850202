//! When the linear loop the margins describe is not the whole loop.

use crate::control::controller::{Actuator, Gains};
use crate::sim::scenario::Scenario;
use crate::sim::sim64;

/// One line per nonlinearity that acts in `sc`'s step response with gains `g`: the torque limits
/// (if the command reaches one) and the MR damper. Empty: the margins describe the loop as run.
pub fn nonlinear_notes(sc: &Scenario, g: Gains) -> Vec<String> {
    let mut notes = Vec::new();
    let c = &sc.controller;
    let tr = sim64::simulate(sc, g);
    let hits =
        tr.u.iter()
            .filter(|&&u| u >= c.u_max || u <= c.u_min)
            .count();
    if hits > 0 {
        notes.push(format!(
            "the torque limits [{}, {}] N m are active in the step ({hits} of {} samples): the \
             margins are of the linear loop with the ideal actuator",
            c.u_min,
            c.u_max,
            tr.u.len()
        ));
    }
    if let Actuator::MrDamper { .. } = c.actuator {
        notes.push(
            "the MR damper is in the loop: the margins are of the linear loop with the ideal \
             actuator"
                .to_string(),
        );
    }
    notes
}
