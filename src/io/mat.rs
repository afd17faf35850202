//! MATLAB Level 5 MAT-files (what `save` writes by default, compressed or not), read with the
//! `matfile` crate: the numeric arrays, by name, as f64.

use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};
use crate::io::table::check_file_size;

/// How many times its size a MAT-file may take in memory while read: the file itself, the
/// decompressed arrays and their f64 copies.
const MEMORY_FACTOR: u64 = 16;

/// One numeric array of a MAT-file, real part in column-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct Variable {
    pub name: String,
    /// MATLAB's size (rows, columns, ...).
    pub size: Vec<usize>,
    pub data: Vec<f64>,
    pub complex: bool,
}

impl Variable {
    /// The elements when the array is a vector (1 x N or N x 1, N >= 1).
    pub fn vector(&self) -> Option<&[f64]> {
        let non_unit = self.size.iter().filter(|&&d| d != 1).count();
        (non_unit <= 1 && !self.data.is_empty()).then_some(&self.data[..])
    }

    /// "1x500 double" style description for messages.
    pub fn shape(&self) -> String {
        self.size
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("x")
    }
}

/// Whether `bytes` (the start of a file) is a MAT-file's header.
pub fn is_mat(bytes: &[u8]) -> bool {
    bytes.starts_with(b"MATLAB 5.0 MAT-file") || bytes.starts_with(b"MATLAB 7.3 MAT-file")
}

/// Reads every numeric array of the MAT-file at `path` (other MATLAB types, e.g. structs, cells
/// and objects such as `iddata`, are not read).
pub fn read(path: &Path) -> Result<Vec<Variable>> {
    let name = path.display().to_string();
    let mut file = std::fs::File::open(path).map_err(|e| Error::input(&name, e.to_string()))?;
    let size = file
        .metadata()
        .map_err(|e| Error::input(&name, e.to_string()))?
        .len();
    check_file_size(size, MEMORY_FACTOR, &name)?;
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes)
        .map_err(|e| Error::input(&name, format!("cannot read: {e}")))?;
    parse(&bytes, &name)
}

/// Parses MAT-file bytes; `source` names them in messages.
pub fn parse(bytes: &[u8], source: &str) -> Result<Vec<Variable>> {
    if bytes.starts_with(b"MATLAB 7.3 MAT-file") {
        return Err(Error::input(
            source,
            "a MATLAB 7.3 (HDF5) MAT-file: save it as Level 5 with save(..., '-v7')",
        ));
    }
    if bytes.len() < 128 || !is_mat(bytes) {
        return Err(Error::input(
            source,
            "not a MATLAB Level 5 MAT-file (no 'MATLAB 5.0 MAT-file' header)",
        ));
    }
    let mat = matfile::MatFile::parse(bytes).map_err(|e| {
        Error::input(
            source,
            format!(
                "cannot read the MAT-file: {e} (a Level 5 file with numeric arrays is expected)"
            ),
        )
    })?;
    Ok(mat
        .arrays()
        .iter()
        .map(|a| {
            let (data, complex) = real_part(a.data());
            Variable {
                name: a.name().to_string(),
                size: a.size().clone(),
                data,
                complex,
            }
        })
        .collect())
}

fn real_part(d: &matfile::NumericData) -> (Vec<f64>, bool) {
    use matfile::NumericData as N;
    fn conv<T: Copy + Into<f64>, I>(real: &[T], imag: &Option<I>) -> (Vec<f64>, bool) {
        (real.iter().map(|&v| v.into()).collect(), imag.is_some())
    }
    match d {
        N::Int8 { real, imag } => conv(real, imag),
        N::UInt8 { real, imag } => conv(real, imag),
        N::Int16 { real, imag } => conv(real, imag),
        N::UInt16 { real, imag } => conv(real, imag),
        N::Int32 { real, imag } => conv(real, imag),
        N::UInt32 { real, imag } => conv(real, imag),
        // 64-bit integers above 2^53 lose digits as f64, as they do in MATLAB's double().
        N::Int64 { real, imag } => (real.iter().map(|&v| v as f64).collect(), imag.is_some()),
        N::UInt64 { real, imag } => (real.iter().map(|&v| v as f64).collect(), imag.is_some()),
        N::Single { real, imag } => conv(real, imag),
        N::Double { real, imag } => (real.clone(), imag.is_some()),
    }
}
