//! Category tables of the category-level benchmarks, with the symmetries their evaluation and
//! losses use (docs/evaluation.md, docs/design.md §5).

/// How a category's canonical frame may rotate without changing the object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Symmetry {
    /// No rotational symmetry.
    None,
    /// Continuous symmetry about the canonical y axis (bottle, bowl, can, glass).
    ContinuousY,
    /// Continuous about y only when the handle is not visible (NOCS's mug); otherwise none.
    ContinuousYUnlessHandleVisible,
}

impl Symmetry {
    /// The per-axis symmetry codes the losses take (`[0, 1, 0]` for continuous about y); a
    /// mug-like class is symmetric only when its handle is not visible.
    pub fn codes(self, handle_visible: bool) -> opt_geometry::SymmetryCodes {
        match self {
            Symmetry::ContinuousY => opt_geometry::SymmetryCodes::CONTINUOUS_Y,
            Symmetry::ContinuousYUnlessHandleVisible if !handle_visible => {
                opt_geometry::SymmetryCodes::CONTINUOUS_Y
            }
            _ => opt_geometry::SymmetryCodes::NONE,
        }
    }
}

/// One category of a benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Category {
    /// Class id as the dataset numbers it (1-based; 0 is background).
    pub id: u32,
    /// Class name as the dataset spells it.
    pub name: &'static str,
    /// Rotational symmetry.
    pub symmetry: Symmetry,
}

/// The categories of one benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CategoryTable {
    /// Benchmark name.
    pub dataset: &'static str,
    /// Categories in id order.
    pub categories: &'static [Category],
}

impl CategoryTable {
    /// The category with this id.
    pub fn by_id(&self, id: u32) -> Option<&'static Category> {
        self.categories.iter().find(|c| c.id == id)
    }

    /// The category with this name (exact spelling).
    pub fn by_name(&self, name: &str) -> Option<&'static Category> {
        self.categories.iter().find(|c| c.name == name)
    }

    /// Whether an instance of class `id` is treated as symmetric about y: the class is
    /// continuously symmetric, or it is a mug-like class whose handle is not visible
    /// (`handle_visible = false`). Unknown ids are not symmetric.
    pub fn is_y_symmetric(&self, id: u32, handle_visible: bool) -> bool {
        match self.by_id(id).map(|c| c.symmetry) {
            Some(Symmetry::ContinuousY) => true,
            Some(Symmetry::ContinuousYUnlessHandleVisible) => !handle_visible,
            Some(Symmetry::None) | None => false,
        }
    }
}

const fn cat(id: u32, name: &'static str, symmetry: Symmetry) -> Category {
    Category { id, name, symmetry }
}

/// NOCS CAMERA25 / REAL275: 1 bottle, 2 bowl, 3 camera, 4 can, 5 laptop, 6 mug.
pub const NOCS: CategoryTable = CategoryTable {
    dataset: "nocs",
    categories: &[
        cat(1, "bottle", Symmetry::ContinuousY),
        cat(2, "bowl", Symmetry::ContinuousY),
        cat(3, "camera", Symmetry::None),
        cat(4, "can", Symmetry::ContinuousY),
        cat(5, "laptop", Symmetry::None),
        cat(6, "mug", Symmetry::ContinuousYUnlessHandleVisible),
    ],
};

/// HouseCat6D: 10 classes; bottle, can and glass are symmetric (handle visibility is always 1).
pub const HOUSECAT6D: CategoryTable = CategoryTable {
    dataset: "housecat6d",
    categories: &[
        cat(1, "box", Symmetry::None),
        cat(2, "bottle", Symmetry::ContinuousY),
        cat(3, "can", Symmetry::ContinuousY),
        cat(4, "cup", Symmetry::None),
        cat(5, "remote", Symmetry::None),
        cat(6, "teapot", Symmetry::None),
        cat(7, "cutlery", Symmetry::None),
        cat(8, "glass", Symmetry::ContinuousY),
        cat(9, "shoe", Symmetry::None),
        cat(10, "tube", Symmetry::None),
    ],
};

#[cfg(test)]
mod tests {

    #[test]
    fn symmetry_codes_of_the_tables() {
        let bottle = NOCS.by_name("bottle").unwrap().symmetry;
        assert_eq!(bottle.codes(false).codes(), [0, 1, 0]);
        let mug = NOCS.by_name("mug").unwrap().symmetry;
        assert_eq!(mug.codes(true).codes(), [0, 0, 0]);
        assert_eq!(mug.codes(false).codes(), [0, 1, 0]);
        assert_eq!(
            NOCS.by_name("laptop")
                .unwrap()
                .symmetry
                .codes(false)
                .codes(),
            [0, 0, 0]
        );
    }

    use super::*;

    #[test]
    fn tables_are_numbered_one_to_n() {
        for table in [NOCS, HOUSECAT6D] {
            for (i, c) in table.categories.iter().enumerate() {
                assert_eq!(c.id as usize, i + 1, "{}: {}", table.dataset, c.name);
                assert_eq!(table.by_name(c.name), Some(c));
            }
        }
        assert_eq!(NOCS.categories.len(), 6);
        assert_eq!(HOUSECAT6D.categories.len(), 10);
    }

    #[test]
    fn symmetry_follows_eval_md() {
        let sym: Vec<_> = NOCS
            .categories
            .iter()
            .filter(|c| NOCS.is_y_symmetric(c.id, true))
            .map(|c| c.name)
            .collect();
        assert_eq!(sym, ["bottle", "bowl", "can"]);
        assert!(NOCS.is_y_symmetric(6, false));
        assert!(!NOCS.is_y_symmetric(6, true));
        let sym: Vec<_> = HOUSECAT6D
            .categories
            .iter()
            .filter(|c| HOUSECAT6D.is_y_symmetric(c.id, true))
            .map(|c| c.name)
            .collect();
        assert_eq!(sym, ["bottle", "can", "glass"]);
        assert!(!NOCS.is_y_symmetric(99, false));
    }
}
