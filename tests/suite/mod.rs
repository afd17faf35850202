pub mod util;

mod closed_loop;
mod discretisation;
