//! Per-class aggregation and the paper's table layout.

use crate::error::{check_finite, MetricsError};
use crate::estimate::summarize_errors;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// The metrics of one image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageMetrics {
    /// Mean log density over the image's annotations.
    pub log_likelihood: f64,
    /// Spread in degrees.
    pub spread_deg: f64,
    /// Error of the single estimate in degrees (min over the annotations).
    pub error_deg: f64,
}

/// Aggregated metrics of a class (or of the class average).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClassMetrics {
    /// Mean over images of the per-image log likelihood.
    pub log_likelihood: f64,
    /// Mean spread in degrees.
    pub spread_deg: f64,
    /// Fraction of images with error ≤ 15°.
    pub acc15: f64,
    /// Fraction of images with error ≤ 30°.
    pub acc30: f64,
    /// Median error in degrees.
    pub median_deg: f64,
    /// Number of images.
    pub count: usize,
}

impl ClassMetrics {
    /// Aggregates per-image metrics; errors on an empty or non-finite input.
    pub fn from_images(images: &[ImageMetrics]) -> Result<ClassMetrics, MetricsError> {
        if images.is_empty() {
            return Err(MetricsError::Empty { what: "class" });
        }
        let ll: Vec<f64> = images.iter().map(|m| m.log_likelihood).collect();
        let spread: Vec<f64> = images.iter().map(|m| m.spread_deg).collect();
        let err: Vec<f64> = images.iter().map(|m| m.error_deg).collect();
        check_finite("log likelihoods", &ll)?;
        check_finite("spreads", &spread)?;
        let s = summarize_errors(&err)?;
        let n = images.len() as f64;
        Ok(ClassMetrics {
            log_likelihood: ll.iter().sum::<f64>() / n,
            spread_deg: spread.iter().sum::<f64>() / n,
            acc15: s.acc15,
            acc30: s.acc30,
            median_deg: s.median_deg,
            count: images.len(),
        })
    }

    /// The unweighted mean over classes of each field (the paper's "avg." column);
    /// `count` is the total.
    pub fn average<'a>(classes: impl IntoIterator<Item = &'a ClassMetrics>) -> Result<ClassMetrics, MetricsError> {
        let v: Vec<&ClassMetrics> = classes.into_iter().collect();
        if v.is_empty() {
            return Err(MetricsError::Empty { what: "class list" });
        }
        let n = v.len() as f64;
        let mean = |f: fn(&ClassMetrics) -> f64| v.iter().map(|c| f(c)).sum::<f64>() / n;
        Ok(ClassMetrics {
            log_likelihood: mean(|c| c.log_likelihood),
            spread_deg: mean(|c| c.spread_deg),
            acc15: mean(|c| c.acc15),
            acc30: mean(|c| c.acc30),
            median_deg: mean(|c| c.median_deg),
            count: v.iter().map(|c| c.count).sum(),
        })
    }
}

/// Per-class results plus their average.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Metrics per class name (SYMSOL shape names `cone`, `cyl`, `tet`, `cube`, `icosa`,
    /// `sphereX`, `cylO`, `tetX`, or any other labels).
    pub per_class: BTreeMap<String, ClassMetrics>,
    /// Unweighted mean over the classes (the paper's "avg."); `count` is the total.
    pub mean: ClassMetrics,
    /// All images pooled, whatever their class (the median is the median of all errors).
    pub overall: ClassMetrics,
}

/// Collects per-image metrics by class.
#[derive(Debug, Clone, Default)]
pub struct ReportBuilder {
    images: BTreeMap<String, Vec<ImageMetrics>>,
}

impl ReportBuilder {
    /// An empty builder.
    pub fn new() -> ReportBuilder {
        ReportBuilder::default()
    }

    /// Adds the metrics of one image of class `class`.
    pub fn add(&mut self, class: &str, metrics: ImageMetrics) {
        self.images.entry(class.to_string()).or_default().push(metrics);
    }

    /// Number of images added so far.
    pub fn len(&self) -> usize {
        self.images.values().map(Vec::len).sum()
    }

    /// Whether no image was added.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Aggregates; errors if nothing was added or a value is not finite.
    pub fn finish(&self) -> Result<Report, MetricsError> {
        let mut per_class = BTreeMap::new();
        for (name, imgs) in &self.images {
            per_class.insert(name.clone(), ClassMetrics::from_images(imgs)?);
        }
        let mean = ClassMetrics::average(per_class.values())?;
        let all: Vec<ImageMetrics> = self.images.values().flatten().copied().collect();
        let overall = ClassMetrics::from_images(&all)?;
        Ok(Report { per_class, mean, overall })
    }
}

/// The paper's column order and headers.
const SYMSOL1: [(&str, &str); 5] =
    [("cone", "cone"), ("cyl", "cyl."), ("tet", "tet."), ("cube", "cube"), ("icosa", "ico.")];
const SYMSOL2: [(&str, &str); 3] = [("sphereX", "sphX"), ("cylO", "cylO"), ("tetX", "tetX")];
/// Pascal3D+'s twelve classes in the order of the paper's Table 3 (and IPDF's).
const PASCAL3D: [(&str, &str); 12] = [
    ("aeroplane", "aero"),
    ("bicycle", "bike"),
    ("boat", "boat"),
    ("bottle", "bottle"),
    ("bus", "bus"),
    ("car", "car"),
    ("chair", "chair"),
    ("diningtable", "table"),
    ("motorbike", "mbike"),
    ("sofa", "sofa"),
    ("train", "train"),
    ("tvmonitor", "tv"),
];

impl Report {
    /// Markdown tables in the paper's layout: one per data set present — SYMSOL I
    /// (cone, cyl., tet., cube, ico., avg.), SYMSOL II (sphX, cylO, tetX, avg.), Pascal3D+
    /// (the twelve classes in Table 3's order, avg. = the class mean) and any other classes
    /// (alphabetical, avg.) — with one row per metric. Each avg. is over that table's columns.
    pub fn markdown(&self) -> String {
        let mut out = String::new();
        let known: Vec<&str> = SYMSOL1.iter().chain(SYMSOL2.iter()).chain(PASCAL3D.iter()).map(|c| c.0).collect();
        let others: Vec<(String, String)> =
            self.per_class.keys().filter(|k| !known.contains(&k.as_str())).map(|k| (k.clone(), k.clone())).collect();
        let owned = |cols: &[(&str, &str)]| -> Vec<(String, String)> {
            cols.iter()
                .filter(|c| self.per_class.contains_key(c.0))
                .map(|c| (c.0.to_string(), c.1.to_string()))
                .collect()
        };
        for (title, cols) in [
            ("SYMSOL I", owned(&SYMSOL1)),
            ("SYMSOL II", owned(&SYMSOL2)),
            ("Pascal3D+", owned(&PASCAL3D)),
            ("Other classes", others),
        ] {
            if cols.is_empty() {
                continue;
            }
            if !out.is_empty() {
                out.push('\n');
            }
            self.table(&mut out, title, &cols);
        }
        out
    }

    fn table(&self, out: &mut String, title: &str, cols: &[(String, String)]) {
        let classes: Vec<&ClassMetrics> = cols.iter().map(|c| &self.per_class[&c.0]).collect();
        let avg = ClassMetrics::average(classes.iter().copied()).expect("non-empty table");
        let _ = write!(out, "| {title} |");
        for c in cols {
            let _ = write!(out, " {} |", c.1);
        }
        out.push_str(" avg. |\n|---|");
        for _ in 0..=cols.len() {
            out.push_str("---:|");
        }
        out.push('\n');
        type Row = (&'static str, fn(&ClassMetrics) -> String);
        let rows: [Row; 6] = [
            ("log likelihood ↑", |c| format!("{:.2}", c.log_likelihood)),
            ("spread (°) ↓", |c| format!("{:.2}", c.spread_deg)),
            ("Acc@15 ↑", |c| format!("{:.3}", c.acc15)),
            ("Acc@30 ↑", |c| format!("{:.3}", c.acc30)),
            ("median error (°) ↓", |c| format!("{:.2}", c.median_deg)),
            ("images", |c| c.count.to_string()),
        ];
        for (name, f) in rows {
            let _ = write!(out, "| {name} |");
            for c in classes.iter().copied().chain(std::iter::once(&avg)) {
                let _ = write!(out, " {} |", f(c));
            }
            out.push('\n');
        }
    }
}
