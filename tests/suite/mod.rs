pub mod util;

mod cascade;
mod cli_simulate;
mod cli_tune;
mod closed_loop;
mod damper;
mod discretisation;
mod ga;
mod gpu_parity;
mod identify;
mod kernel_parity;
mod margins;
mod robust;
mod shader_layout;
mod stepinfo;
mod track;
