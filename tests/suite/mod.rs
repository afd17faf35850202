pub mod util;

mod closed_loop;
mod discretisation;
mod shader_layout;
mod stepinfo;
mod kernel_parity;
mod cli_simulate;
mod gpu_parity;
mod identify;
mod track;
mod robust;
mod ga;
mod cli_tune;
