use ibl_gpu::controller::Gains;
use ibl_gpu::sim64;

use super::util::*;

/// SPEC section 4: J(0.6733, 0.7145, 0.0952) = 12.5101 (f64, Ts 0.1, P 100, exact, textbook).
#[test]
fn paper_gains_give_the_specified_j() {
    let ev = sim64::evaluate(&paper_scenario(), Gains::PAPER);
    eprintln!("{:?}", ev.terms);
    assert!((ev.cost - 12.5101).abs() < 5e-5, "J = {}", ev.cost);
}
