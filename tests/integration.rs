//! One test binary (ripgrep's layout): each module covers one part of ibl-gpu.

mod suite;
