//! Files in and out: the settings schema ([`config`]), numeric tables as labs write them
//! ([`table`], with two-column (x, y) tables in [`xy_csv`]) and MATLAB MAT-files ([`mat`]), atomic
//! outputs ([`output`]) and figures ([`plot`]).

pub mod config;
pub mod gains;
pub mod mat;
pub mod output;
pub mod plot;
pub mod table;
pub mod xy_csv;
