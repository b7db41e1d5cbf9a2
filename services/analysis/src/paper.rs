//! The paper's published numbers, in one place: Table I (97 people over the web) and the share
//! of positive rewards of its earlier 18-person study. The calibration of the simulated
//! teachers and the tables of `docs/table1.md` read them from here.

/// One line of Table I: the measure's name in `measure_values`, the label, the means of the
/// baseline and of UNDO, and the published t(96) and p.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Table1Line {
    pub measure: &'static str,
    pub label: &'static str,
    pub baseline: f64,
    pub undo: f64,
    pub t: f64,
    pub p: &'static str,
}

/// Table I of the paper, in its order.
pub const TABLE1: [Table1Line; 5] = [
    Table1Line {
        measure: "unique_states",
        label: "# states",
        baseline: 48.3,
        undo: 42.0,
        t: -2.26,
        p: ".01",
    },
    Table1Line {
        measure: "failures",
        label: "# F",
        baseline: 6.94,
        undo: 4.37,
        t: -3.76,
        p: "<.001",
    },
    Table1Line {
        measure: "failures_before_goal",
        label: "# F before G",
        baseline: 6.4,
        undo: 3.87,
        t: -3.70,
        p: "<.001",
    },
    Table1Line {
        measure: "actions_to_goal",
        label: "# actions to G",
        baseline: 208.86,
        undo: 164.93,
        t: -2.25,
        p: ".01",
    },
    Table1Line {
        measure: "actions",
        label: "# actions",
        baseline: 255.68,
        undo: 224.2,
        t: -1.32,
        p: ".095",
    },
];

/// The mean share of positive rewards over whole sessions, and its standard deviation across
/// people: "The mean percentage of positive rewards for players was 69.8%, (standard
/// deviation: 9)" (section III, the 18-person study; of the first quarter the paper says only
/// that most people already gave more positive than negative rewards).
pub const POSITIVE_SHARE: (f64, f64) = (0.698, 0.09);
