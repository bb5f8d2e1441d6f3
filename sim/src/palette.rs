//! Named colours. Landmarks and buildings carry a colour *name* (it goes into instructions and
//! OpenFly's `color` attribute) and the renderer looks the name up here, so the word and the
//! pixels can never disagree.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ColorName {
    Red,
    Orange,
    Yellow,
    Green,
    Blue,
    Purple,
    Pink,
    White,
    Black,
    Grey,
    DarkGrey,
    Beige,
    Brown,
    Teal,
    Cream,
    Brick,
    Terracotta,
    Glass,
    Silver,
}

impl ColorName {
    /// Linear-ish RGB in 0..1.
    pub fn rgb(self) -> [f32; 3] {
        match self {
            ColorName::Red => [0.82, 0.12, 0.10],
            ColorName::Orange => [0.95, 0.50, 0.08],
            ColorName::Yellow => [0.95, 0.85, 0.15],
            ColorName::Green => [0.20, 0.60, 0.22],
            ColorName::Blue => [0.12, 0.30, 0.85],
            ColorName::Purple => [0.50, 0.20, 0.70],
            ColorName::Pink => [0.95, 0.50, 0.70],
            ColorName::White => [0.92, 0.92, 0.90],
            ColorName::Black => [0.10, 0.10, 0.11],
            ColorName::Grey => [0.58, 0.58, 0.60],
            ColorName::DarkGrey => [0.33, 0.34, 0.36],
            ColorName::Beige => [0.80, 0.74, 0.60],
            ColorName::Brown => [0.45, 0.30, 0.18],
            ColorName::Teal => [0.15, 0.52, 0.55],
            ColorName::Cream => [0.93, 0.88, 0.74],
            ColorName::Brick => [0.66, 0.28, 0.20],
            ColorName::Terracotta => [0.80, 0.42, 0.28],
            ColorName::Glass => [0.40, 0.55, 0.68],
            ColorName::Silver => [0.75, 0.77, 0.80],
        }
    }

    /// The word an instruction uses.
    pub fn word(self) -> &'static str {
        match self {
            ColorName::Red => "red",
            ColorName::Orange => "orange",
            ColorName::Yellow => "yellow",
            ColorName::Green => "green",
            ColorName::Blue => "blue",
            ColorName::Purple => "purple",
            ColorName::Pink => "pink",
            ColorName::White => "white",
            ColorName::Black => "black",
            ColorName::Grey => "grey",
            ColorName::DarkGrey => "dark grey",
            ColorName::Beige => "beige",
            ColorName::Brown => "brown",
            ColorName::Teal => "teal",
            ColorName::Cream => "cream-coloured",
            ColorName::Brick => "red-brick",
            ColorName::Terracotta => "terracotta",
            ColorName::Glass => "glass",
            ColorName::Silver => "silver",
        }
    }
}

/// The vivid colours landmarks are painted in: far apart, so that colour identifies.
pub const LANDMARK_COLORS: [ColorName; 8] = [
    ColorName::Red,
    ColorName::Orange,
    ColorName::Yellow,
    ColorName::Blue,
    ColorName::Purple,
    ColorName::Pink,
    ColorName::White,
    ColorName::Teal,
];
