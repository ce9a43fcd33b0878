//! The input box of the unattended station: a densely packed box of cubes, `columns × rows ×
//! layers`, that the loading arm empties one position at a time — the top layer first, row by row,
//! column by column — and the record of what became of every position.
//!
//! Frames: a position's pick pose is in the arm's base frame (mm): column `c` along +x and row `r`
//! along +y from `origin_mm` (the centre of the cube at column 0, row 0), at the pick height of its
//! layer (`layer_pick_z_mm[layer]`, layer 0 the top).

use serde::{Deserialize, Serialize};
use std::fmt;

/// One place in the input box (all 0-based).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct InputPosition {
    pub layer: u32,
    pub row: u32,
    pub column: u32,
}

impl fmt::Display for InputPosition {
    /// `L1 R2 C3`, 1-based as printed on the box.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "L{} R{} C{}", self.layer + 1, self.row + 1, self.column + 1)
    }
}

/// The shape of an input box.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoxShape {
    pub columns: u32,
    pub rows: u32,
    pub layers: u32,
}

impl BoxShape {
    pub fn len(&self) -> usize {
        (self.columns * self.rows * self.layers) as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The `i`-th position in picking order (top layer first, then row, then column).
    pub fn position(&self, i: usize) -> Option<InputPosition> {
        if i >= self.len() {
            return None;
        }
        let per_layer = (self.columns * self.rows) as usize;
        let (layer, rest) = (i / per_layer, i % per_layer);
        let (row, column) = (rest / self.columns as usize, rest % self.columns as usize);
        Some(InputPosition { layer: layer as u32, row: row as u32, column: column as u32 })
    }

    /// Every position in picking order.
    pub fn positions(&self) -> impl Iterator<Item = InputPosition> + '_ {
        (0..self.len()).filter_map(|i| self.position(i))
    }

    /// The index of a position in picking order.
    pub fn index(&self, p: InputPosition) -> Option<usize> {
        (p.layer < self.layers && p.row < self.rows && p.column < self.columns)
            .then(|| ((p.layer * self.rows + p.row) * self.columns + p.column) as usize)
    }
}

impl std::str::FromStr for BoxShape {
    type Err = String;
    /// `COLSxROWSxLAYERS`, e.g. `8x6x2`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let n: Vec<u32> = s
            .split(['x', 'X'])
            .map(|p| p.trim().parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("{s:?}: an input box is COLSxROWSxLAYERS, e.g. 8x6x2"))?;
        match n[..] {
            [columns, rows, layers] if columns > 0 && rows > 0 && layers > 0 && columns * rows * layers <= 100_000 => {
                Ok(Self { columns, rows, layers })
            }
            [_, _, _] => {
                Err(format!("{s:?}: each of columns, rows and layers is 1 or more, at most 100 000 positions"))
            }
            _ => Err(format!("{s:?}: an input box is COLSxROWSxLAYERS, e.g. 8x6x2")),
        }
    }
}

impl fmt::Display for BoxShape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}x{}", self.columns, self.rows, self.layers)
    }
}

pub use crate::station::record::PositionState;

/// The counts of `cubeqc input status` and of a run's summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoxCounts {
    pub picked: usize,
    pub empty: usize,
    pub failed: usize,
    /// Cubes the cup lost on the way to the platform.
    pub dropped: usize,
    /// Positions not yet accounted for (a position being picked included).
    pub to_go: usize,
}

impl BoxCounts {
    /// The counts of a box of `shape` whose recorded positions have these states (a position being
    /// picked counts as to go).
    pub fn of(shape: BoxShape, states: impl IntoIterator<Item = PositionState>) -> Self {
        let mut c = BoxCounts::default();
        for s in states {
            match s {
                PositionState::Picked => c.picked += 1,
                PositionState::Empty => c.empty += 1,
                PositionState::Failed => c.failed += 1,
                PositionState::Dropped => c.dropped += 1,
                PositionState::Picking => {}
            }
        }
        c.to_go = shape.len().saturating_sub(c.picked + c.empty + c.failed + c.dropped);
        c
    }

    /// `input box B: P picked, E empty, F failed[, D dropped], R to go`.
    pub fn line(&self, id: &str) -> String {
        let dropped = if self.dropped > 0 { format!(", {} dropped", self.dropped) } else { String::new() };
        format!(
            "input box {id}: {} picked, {} empty, {} failed{dropped}, {} to go",
            self.picked, self.empty, self.failed, self.to_go
        )
    }
}

/// What the loading arm did at one position.
#[derive(Clone, Debug, PartialEq)]
pub struct PositionOutcome {
    pub position: InputPosition,
    pub state: PositionState,
    pub note: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_go_top_layer_first_row_by_row() {
        let b: BoxShape = "3x2x2".parse().unwrap();
        assert_eq!(b.len(), 12);
        let p: Vec<InputPosition> = b.positions().collect();
        assert_eq!(p[0], InputPosition { layer: 0, row: 0, column: 0 });
        assert_eq!(p[2], InputPosition { layer: 0, row: 0, column: 2 });
        assert_eq!(p[3], InputPosition { layer: 0, row: 1, column: 0 });
        assert_eq!(p[6], InputPosition { layer: 1, row: 0, column: 0 });
        assert_eq!(p[11], InputPosition { layer: 1, row: 1, column: 2 });
        for (i, q) in p.iter().enumerate() {
            assert_eq!(b.index(*q), Some(i));
        }
        assert_eq!(b.index(InputPosition { layer: 2, row: 0, column: 0 }), None);
        assert_eq!(p[4].to_string(), "L1 R2 C2");
    }

    #[test]
    fn a_box_shape_is_three_positive_numbers() {
        assert_eq!("8x6x2".parse::<BoxShape>().unwrap().len(), 96);
        for bad in ["8x6", "8x0x2", "axbxc", "8x6x2x1", ""] {
            assert!(bad.parse::<BoxShape>().is_err(), "{bad}");
        }
        assert_eq!("8x6x2".parse::<BoxShape>().unwrap().to_string(), "8x6x2");
    }

    #[test]
    fn states_are_stored_and_parsed_in_one_place() {
        for s in PositionState::ALL {
            assert_eq!(s.as_str().parse::<PositionState>().unwrap(), *s);
        }
        assert!("gone".parse::<PositionState>().is_err());
        assert!(!PositionState::Picking.is_final() && PositionState::Empty.is_final());
        // 96 positions, of which 3 picked, 1 empty, 1 failed and 1 being picked: 91 to go.
        let states = [PositionState::Picked; 3].into_iter().chain([
            PositionState::Empty,
            PositionState::Failed,
            PositionState::Picking,
        ]);
        let shape: BoxShape = "8x6x2".parse().unwrap();
        assert_eq!(BoxCounts::of(shape, states), BoxCounts { picked: 3, empty: 1, failed: 1, dropped: 0, to_go: 91 });
        let c = BoxCounts { picked: 90, empty: 5, failed: 1, dropped: 0, to_go: 0 };
        assert_eq!(c.line("B1"), "input box B1: 90 picked, 5 empty, 1 failed, 0 to go");
    }
}
