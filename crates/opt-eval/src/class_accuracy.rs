//! Pose accuracy per class: what training validation and `opt eval` report for every protocol
//! (ground-truth masks and classes, so each object is scored once, without detection or AP), in
//! one short table a person reads and one JSON record for metrics files.

use std::collections::BTreeMap;
use std::fmt::Write;

use crate::pose_error::PoseAccuracy;

/// The (°, cm) thresholds of the table's columns (all four are in the JSON).
const TABLE_THRESHOLDS: [(f64, f64); 2] = [(5.0, 2.0), (10.0, 5.0)];

/// The objects a figure needs to resolve a few percent: at 256 the 95 % interval of an accuracy
/// near 50 % is ±6 points, at 64 it is ±12 (docs/evaluation.md, "How many objects").
pub const RESOLVING_OBJECTS: usize = 256;

/// Pose errors grouped by class name, and over every object.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClassPoseAccuracy {
    all: PoseAccuracy,
    classes: BTreeMap<String, PoseAccuracy>,
}

impl ClassPoseAccuracy {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one object of class `class` with its (rotation °, translation cm) error.
    pub fn add(&mut self, class: &str, degrees: f64, centimetres: f64) {
        self.all.add(degrees, centimetres);
        self.classes
            .entry(class.to_string())
            .or_default()
            .add(degrees, centimetres);
    }

    /// Every object, whatever its class.
    pub fn all(&self) -> &PoseAccuracy {
        &self.all
    }

    /// Each class's accuracy, by name.
    pub fn classes(&self) -> &BTreeMap<String, PoseAccuracy> {
        &self.classes
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.all.len()
    }

    /// Whether nothing was added.
    pub fn is_empty(&self) -> bool {
        self.all.is_empty()
    }

    /// The mean over classes of each class's figure `key` of [`PoseAccuracy::summary`] (each
    /// class weighs the same, as in the NOCS and Omni6DPose tables); NaN when empty.
    pub fn class_mean(&self, key: &str) -> f64 {
        let values: Vec<f64> = self
            .classes
            .values()
            .filter_map(|a| figure(&a.summary(), key))
            .collect();
        values.iter().sum::<f64>() / values.len() as f64
    }

    /// The figures over every object ([`PoseAccuracy::summary`]'s keys) and the class means of
    /// the mean rotation error and the 10°5cm accuracy (`class_mean_rot_deg`,
    /// `class_mean_10deg5cm`).
    pub fn summary(&self) -> Vec<(String, f64)> {
        let mut out = self.all.summary();
        for key in ["rot_deg", "10deg5cm"] {
            out.push((format!("class_mean_{key}"), self.class_mean(key)));
        }
        out
    }

    /// [`Self::summary`] as a JSON object (a figure that is not finite is `null`).
    pub fn summary_json(&self) -> serde_json::Value {
        let map: serde_json::Map<String, serde_json::Value> = self
            .summary()
            .into_iter()
            .map(|(k, v)| (k, serde_json::json!(v)))
            .collect();
        map.into()
    }

    /// Each class's figures with its object count: `{class: {"objects": n, "rot_deg": …}}`.
    pub fn per_class_json(&self) -> serde_json::Value {
        let map: serde_json::Map<String, serde_json::Value> = self
            .classes
            .iter()
            .map(|(name, acc)| {
                let mut row = serde_json::Map::new();
                row.insert("objects".into(), acc.len().into());
                for (k, v) in acc.summary() {
                    row.insert(k, serde_json::json!(v));
                }
                (name.clone(), row.into())
            })
            .collect();
        map.into()
    }

    /// The short table: one row per class, then every object and the class mean (what
    /// [`table_from_json`] renders of the same figures read back from a metrics line).
    pub fn table(&self) -> String {
        table_from_json(&self.per_class_json(), &self.summary_json()).unwrap_or_default()
    }
}

/// Renders the table of [`ClassPoseAccuracy::per_class_json`]'s record (a metrics line read
/// back): the classes' rows and the row over `all` (`eval`'s figures over every object).
pub fn table_from_json(per_class: &serde_json::Value, all: &serde_json::Value) -> Option<String> {
    let read = |row: &serde_json::Value| -> Vec<(String, f64)> {
        row.as_object()
            .into_iter()
            .flatten()
            .filter_map(|(k, v)| Some((k.clone(), v.as_f64()?)))
            .collect()
    };
    let count = |row: &serde_json::Value| row["objects"].as_u64().map(|n| n as usize);
    let mut rows: Vec<TableRow> = per_class
        .as_object()?
        .iter()
        .map(|(name, row)| TableRow::of(name, count(row), &read(row)))
        .collect();
    let total: usize = rows.iter().filter_map(|r| r.objects).sum();
    let figures = read(all);
    rows.push(TableRow::of("all", Some(total), &figures));
    let mean: Vec<(String, f64)> = ["rot_deg", "10deg5cm"]
        .iter()
        .filter_map(|k| Some((k.to_string(), figure(&figures, &format!("class_mean_{k}"))?)))
        .collect();
    rows.push(TableRow::of("class mean", None, &mean));
    Some(render_table(&rows, total))
}

/// One row of the table; NaN where a figure is absent.
struct TableRow {
    name: String,
    objects: Option<usize>,
    rot_deg: f64,
    rot_median_deg: f64,
    trans_cm: f64,
    accuracies: [f64; TABLE_THRESHOLDS.len()],
}

impl TableRow {
    fn of(name: &str, objects: Option<usize>, figures: &[(String, f64)]) -> Self {
        let get = |k: &str| figure(figures, k).unwrap_or(f64::NAN);
        Self {
            name: name.to_string(),
            objects,
            rot_deg: get("rot_deg"),
            rot_median_deg: get("rot_median_deg"),
            trans_cm: get("trans_cm"),
            accuracies: TABLE_THRESHOLDS.map(|(d, c)| get(&format!("{d}deg{c}cm"))),
        }
    }
}

/// The rows under one header, and the 95 % interval of an accuracy over `objects` objects when
/// they are fewer than [`RESOLVING_OBJECTS`].
fn render_table(rows: &[TableRow], objects: usize) -> String {
    let cell = |x: f64, precision: usize| match x.is_finite() {
        true => format!("{x:>8.precision$}"),
        false => format!("{:>8}", "-"),
    };
    let mut out = String::new();
    let _ = write!(
        out,
        "{:<12}{:>8}{:>8}{:>8}{:>8}",
        "class", "objects", "rot°", "median", "cm"
    );
    for (d, c) in TABLE_THRESHOLDS {
        let _ = write!(out, "{:>8}", format!("{d}°{c}cm"));
    }
    for row in rows {
        let objects = row.objects.map_or(String::new(), |n| n.to_string());
        let _ = write!(
            out,
            "\n{:<12}{objects:>8}{}{}{}",
            row.name,
            cell(row.rot_deg, 1),
            cell(row.rot_median_deg, 1),
            cell(row.trans_cm, 2)
        );
        for a in row.accuracies {
            out.push_str(&cell(a, 1));
        }
    }
    if objects < RESOLVING_OBJECTS {
        let _ = write!(
            out,
            "\n({objects} objects: an accuracy near 50 % is known to ±{:.0} points at 95 %; \
             {RESOLVING_OBJECTS} or more resolve a few percent)",
            interval_half_width(0.5, objects)
        );
    }
    out
}

/// The 95 % normal-approximation half-width, in points, of an accuracy `p` over `n` objects.
pub fn interval_half_width(p: f64, n: usize) -> f64 {
    100.0 * 1.96 * (p * (1.0 - p) / n.max(1) as f64).sqrt()
}

fn figure(figures: &[(String, f64)], key: &str) -> Option<f64> {
    figures.iter().find(|(k, _)| k == key).map(|(_, v)| *v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ClassPoseAccuracy {
        let mut acc = ClassPoseAccuracy::new();
        acc.add("camera", 31.0, 1.0);
        acc.add("camera", 8.0, 1.0);
        acc.add("bottle", 2.0, 1.0);
        acc.add("bottle", 4.0, 3.0);
        acc.add("bottle", 6.0, 1.0);
        acc.add("bottle", 10.0, 6.0);
        acc
    }

    #[test]
    fn class_means_weigh_each_class_once() {
        let acc = sample();
        assert_eq!(acc.len(), 6);
        // camera 50 %, bottle 75 % at 10°5cm: the class mean is 62.5, the object mean 66.7.
        assert!((acc.class_mean("10deg5cm") - 62.5).abs() < 1e-9);
        assert!((acc.all().within(10.0, 5.0) - 4.0 / 6.0).abs() < 1e-12);
        assert!((acc.class_mean("rot_deg") - (19.5 + 5.5) / 2.0).abs() < 1e-9);
        let summary = acc.summary();
        assert!((figure(&summary, "class_mean_10deg5cm").unwrap() - 62.5).abs() < 1e-9);
        assert!(ClassPoseAccuracy::new().class_mean("rot_deg").is_nan());
    }

    #[test]
    fn the_table_has_a_row_per_class_all_and_the_class_mean() {
        let table = sample().table();
        let row = |name: &str| {
            table
                .lines()
                .find(|l| l.starts_with(name))
                .unwrap_or_else(|| panic!("no {name} row in\n{table}"))
                .split_whitespace()
                .map(str::to_string)
                .collect::<Vec<_>>()
        };
        // name, objects, rot°, median rot°, cm, 5°2cm, 10°5cm
        assert_eq!(
            row("camera"),
            ["camera", "2", "19.5", "19.5", "1.00", "0.0", "50.0"]
        );
        assert_eq!(
            row("bottle"),
            ["bottle", "4", "5.5", "5.0", "2.75", "25.0", "75.0"]
        );
        assert_eq!(row("all")[..4], ["all", "6", "10.2", "7.0"]);
        assert_eq!(row("all")[6], "66.7");
        assert_eq!(
            row("class mean"),
            ["class", "mean", "12.5", "-", "-", "-", "62.5"]
        );
        assert!(
            table.contains("(6 objects"),
            "few objects are flagged: {table}"
        );
    }

    #[test]
    fn enough_objects_carry_no_warning() {
        let mut acc = ClassPoseAccuracy::new();
        for i in 0..RESOLVING_OBJECTS {
            acc.add(["mug", "can"][i % 2], i as f64 % 20.0, 1.0);
        }
        assert!(!acc.table().contains("known to"));
        assert!((interval_half_width(0.5, 256) - 6.125).abs() < 1e-3);
        assert!((interval_half_width(0.5, 64) - 12.25).abs() < 1e-3);
    }
}
