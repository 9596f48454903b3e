//! Errors of the PTv3 index computation: each names the argument (coord, orders, patch_size,
//! grid_size, kernel) and what was expected.

use thiserror::Error;

use super::MAX_DEPTH;

#[derive(Debug, Error, PartialEq)]
pub enum Ptv3Error {
    #[error("coord: expected at least one point, got 0")]
    Empty,
    #[error("coord: expected (N,3) values, got a buffer of {0} floats")]
    BadLength(usize),
    #[error("coord[{point}, {axis}]: must be finite, got {value}")]
    NonFinite {
        point: usize,
        axis: usize,
        value: f32,
    },
    #[error("coord: at most {max} points, got {got}")]
    TooMany { got: usize, max: usize },
    #[error("grid_size: must be finite and > 0, got {0}")]
    GridSize(f32),
    #[error("orders: expected one order per stage ({stages} stages, from patch_size), got {got}")]
    OrderCount { stages: usize, got: usize },
    #[error("orders: expected at least one stage, got none")]
    NoStages,
    #[error("orders[{stage}]: must be 0 (z), 1 (z-trans), 2 (hilbert) or 3 (hilbert-trans), got {value}")]
    BadOrder { stage: usize, value: i64 },
    #[error("patch_size[{stage}]: must be >= 1, got 0")]
    PatchSize { stage: usize },
    #[error("{arg}: kernel size must be odd and in 1..=7, got {value}")]
    Kernel { arg: &'static str, value: usize },
    #[error(
        "coord: the cloud spans {cells} grid cells of {grid_size} m on one axis; serialisation \
         depth {depth} exceeds {MAX_DEPTH} bits"
    )]
    TooDeep {
        cells: i64,
        grid_size: f32,
        depth: u32,
    },
    #[error("internal ptv3 index error: {0}")]
    Internal(String),
}

pub type Result<T> = std::result::Result<T, Ptv3Error>;
