//! The floor's texture, as the optical-flow sensor sees it: a map of cells, each with a texture
//! level from 0 (a featureless patch: nothing to track) to 9 (a richly textured floor). The
//! sensor's quality figure (SQUAL-like) and its noise follow the texture under the vehicle.

use serde::{Deserialize, Serialize};

/// The `[flow.floor]` section of a truth profile: rows of digits, north (+y) row first, the
/// map centred on the room's floor centre.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FloorProfile {
    /// Edge length of a cell, m.
    pub cell_m: f64,
    /// Rows of texture digits 0..9, first row at the largest y; every row the same length.
    pub map: Vec<String>,
    /// Texture outside the map, 0..9.
    #[serde(default = "rich")]
    pub outside: u8,
}

fn rich() -> u8 {
    9
}

/// A parsed floor: texture levels 0..1 by cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Floor {
    cell: f64,
    cols: usize,
    rows: usize,
    /// Row-major, row 0 at the largest y.
    level: Vec<f64>,
    outside: f64,
}

impl Floor {
    /// Parses the map; errors name the key and the row and column of a bad cell.
    pub fn parse(p: &FloorProfile) -> Result<Floor, String> {
        if !(p.cell_m.is_finite() && p.cell_m > 0.0) {
            return Err(format!(
                "key `flow.floor.cell_m` must be a positive number, got {}",
                p.cell_m
            ));
        }
        if p.map.is_empty() {
            return Err("key `flow.floor.map` has no rows".into());
        }
        if p.outside > 9 {
            return Err(format!(
                "key `flow.floor.outside` must be a texture digit 0..9, got {}",
                p.outside
            ));
        }
        let cols = p.map[0].chars().count();
        let mut level = Vec::with_capacity(cols * p.map.len());
        for (r, row) in p.map.iter().enumerate() {
            if row.chars().count() != cols {
                return Err(format!(
                    "key `flow.floor.map`: row {} has {} cells, row 1 has {cols} (every row the same length)",
                    r + 1,
                    row.chars().count()
                ));
            }
            for (c, ch) in row.chars().enumerate() {
                let d = ch.to_digit(10).ok_or_else(|| {
                    format!(
                        "key `flow.floor.map`: row {}, column {}: `{ch}` is not a texture digit 0..9",
                        r + 1,
                        c + 1
                    )
                })?;
                level.push(d as f64 / 9.0);
            }
        }
        Ok(Floor {
            cell: p.cell_m,
            cols,
            rows: p.map.len(),
            level,
            outside: p.outside as f64 / 9.0,
        })
    }

    /// Texture level 0..1 under the point (x, y) of the floor (the room's floor centre at 0).
    pub fn texture(&self, x: f64, y: f64) -> f64 {
        let c = (x / self.cell + self.cols as f64 / 2.0).floor();
        let r = (self.rows as f64 / 2.0 - y / self.cell).floor();
        if c < 0.0 || r < 0.0 || c >= self.cols as f64 || r >= self.rows as f64 {
            return self.outside;
        }
        self.level[r as usize * self.cols + c as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn floor(map: &[&str]) -> FloorProfile {
        FloorProfile {
            cell_m: 0.5,
            map: map.iter().map(|s| s.to_string()).collect(),
            outside: 9,
        }
    }

    #[test]
    fn cells_are_found_by_position_north_row_first() {
        let f = Floor::parse(&floor(&["90", "36"])).unwrap();
        assert_eq!(f.texture(-0.25, 0.25), 1.0); // north-west
        assert_eq!(f.texture(0.25, 0.25), 0.0); // north-east: a hole
        assert!((f.texture(-0.25, -0.25) - 3.0 / 9.0).abs() < 1e-12);
        assert!((f.texture(0.25, -0.25) - 6.0 / 9.0).abs() < 1e-12);
        assert_eq!(f.texture(5.0, 0.0), 1.0, "outside the map");
    }

    #[test]
    fn a_map_that_does_not_parse_names_the_key_row_and_column() {
        let e = Floor::parse(&floor(&["99", "9x"])).unwrap_err();
        assert!(
            e.contains("flow.floor.map") && e.contains("row 2, column 2"),
            "{e}"
        );
        let e = Floor::parse(&floor(&["999", "99"])).unwrap_err();
        assert!(e.contains("row 2 has 2 cells"), "{e}");
        let mut p = floor(&["9"]);
        p.cell_m = -1.0;
        assert!(Floor::parse(&p).unwrap_err().contains("flow.floor.cell_m"));
    }
}
