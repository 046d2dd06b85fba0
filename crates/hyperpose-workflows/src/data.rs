//! `hyperpose data`: list and count the examples of a dataset.

use std::io::{BufWriter, ErrorKind, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use hyperpose_data::{pascal3d, symsol, Split};

/// Which dataset a path holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Dataset {
    /// SYMSOL: a TFDS `symmetric_solids` folder, `symsol_dataset.zip`, or its extracted folder.
    Symsol,
    /// Pascal3D+ 1.1 (the folder with Annotations/, Images/, Image_sets/, PASCAL/).
    Pascal3d,
    /// A folder of your own objects: annotations.jsonl and optional objects.json.
    Folder,
    /// A BOP dataset (models/models_info.json and split folders of scenes).
    Bop,
}

impl Dataset {
    fn format(self) -> hyperpose_model::DataFormat {
        match self {
            Dataset::Symsol => hyperpose_model::DataFormat::Symsol,
            Dataset::Pascal3d => hyperpose_model::DataFormat::Pascal3d,
            Dataset::Folder => hyperpose_model::DataFormat::Folder,
            Dataset::Bop => hyperpose_model::DataFormat::Bop,
        }
    }
}

/// A dataset split.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum SplitArg {
    /// The training split.
    Train,
    /// The test split.
    Test,
}

impl From<SplitArg> for Split {
    fn from(s: SplitArg) -> Split {
        match s {
            SplitArg::Train => Split::Train,
            SplitArg::Test => Split::Test,
        }
    }
}

/// What `hyperpose data list` lists.
#[derive(Debug, Clone)]
pub struct ListRequest {
    /// Dataset kind.
    pub dataset: Dataset,
    /// Dataset path.
    pub path: PathBuf,
    /// Split to list.
    pub split: SplitArg,
    /// SYMSOL shapes: `symsol1`, `symsol2`, `all`, or names like `cube,cone`.
    pub shapes: String,
    /// Pascal3D+ classes: `all` or names like `car,chair`.
    pub classes: String,
    /// Folder or BOP objects (names or ids); `None`: all.
    pub objects: Option<String>,
    /// BOP: keep object instances with at least this visible fraction.
    pub min_visib: f64,
    /// BOP: the split folder to list, overriding `split`.
    pub bop_split: Option<String>,
    /// Stop after this many examples.
    pub limit: Option<usize>,
}

/// Writes a line, treating a closed pipe (`| head`) as the end of output.
fn emit(out: &mut impl Write, line: &serde_json::Value) -> Result<bool> {
    match writeln!(out, "{line}") {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == ErrorKind::BrokenPipe => Ok(false),
        Err(e) => Err(e).context("writing to stdout"),
    }
}

/// Writes one JSON object per example of the dataset to `out`, as training and evaluation
/// read it; a closed pipe (`| head`) ends the listing quietly.
pub fn list(a: &ListRequest, out: impl Write) -> Result<()> {
    let limit = a.limit.unwrap_or(usize::MAX);
    let mut out = BufWriter::new(out);
    match a.dataset {
        Dataset::Symsol => {
            let shapes = symsol::parse_shapes(&a.shapes)?;
            for ex in symsol::examples(&a.path, a.split.into(), &shapes)?.take(limit) {
                if !emit(&mut out, &symsol::list_record(&ex?))? {
                    return Ok(());
                }
            }
        }
        Dataset::Pascal3d => {
            let classes = pascal3d::parse_classes(&a.classes)?;
            for ann in pascal3d::annotations(&a.path, a.split.into(), &classes)?.into_iter().take(limit) {
                if !emit(&mut out, &ann.list_record())? {
                    return Ok(());
                }
            }
        }
        Dataset::Folder | Dataset::Bop => {
            let split = match (&a.bop_split, a.dataset) {
                (Some(s), Dataset::Bop) => s.clone(),
                (Some(_), _) => anyhow::bail!("--bop-split applies to --dataset bop only"),
                (None, _) => Split::from(a.split).name().to_string(),
            };
            let objects = a.objects.as_deref().map(crate::common::parse_objects).transpose()?.unwrap_or_default();
            let sel = crate::common::Selection {
                split: &split,
                shapes: Vec::new(),
                classes: Vec::new(),
                objects,
                min_visib_fract: a.min_visib,
            };
            let source = crate::common::data_source(&a.path, a.dataset.format(), &sel)?;
            let (instances, _) = hyperpose_data::loader::object_instances(&source)?.expect("a folder or BOP source");
            for inst in instances.into_iter().take(limit) {
                if !emit(&mut out, &hyperpose_data::objects::list_record(&inst))? {
                    return Ok(());
                }
            }
        }
    }
    match out.flush() {
        Err(e) if e.kind() != ErrorKind::BrokenPipe => Err(e).context("writing to stdout"),
        _ => Ok(()),
    }
}

/// The number of examples per split and shape (SYMSOL), class (Pascal3D+) or object
/// (folder, BOP), with a total per split; a split the dataset lacks is `null` (with a
/// warning on stderr).
pub fn stats(dataset: Dataset, path: &Path, classes: &str, min_visib: f64) -> Result<serde_json::Value> {
    let mut report = serde_json::Map::new();
    for split in [Split::Train, Split::Test] {
        let counts: Result<serde_json::Map<String, serde_json::Value>, hyperpose_data::DataError> = match dataset {
            Dataset::Symsol => symsol::count_shapes(path, split)
                .map(|c| c.into_iter().map(|(s, n)| (s.name().to_string(), n.into())).collect()),
            Dataset::Pascal3d => pascal3d::parse_classes(classes)
                .and_then(|classes| pascal3d::count_classes(path, split, &classes))
                .map(|c| c.into_iter().map(|(k, n)| (k, n.into())).collect()),
            Dataset::Folder => hyperpose_data::folder::count_objects(path, split)
                .map(|c| c.into_iter().map(|(k, n)| (k, n.into())).collect()),
            Dataset::Bop => {
                let options = hyperpose_data::bop::BopOptions { min_visib_fract: min_visib, ..Default::default() };
                hyperpose_data::bop::count_objects(path, split.name(), &options)
                    .map(|c| c.into_iter().map(|(k, n)| (k, n.into())).collect())
            }
        };
        match counts {
            Ok(mut c) => {
                let total: u64 = c.values().filter_map(|v| v.as_u64()).sum();
                c.insert("total".into(), total.into());
                report.insert(split.name().into(), c.into());
            }
            // A dataset may hold one split only: say so and keep going.
            Err(e @ hyperpose_data::DataError::MissingSplit { .. }) => {
                eprintln!("warning: {e}");
                report.insert(split.name().into(), serde_json::Value::Null);
            }
            Err(e) => return Err(e.into()),
        }
    }
    if report.values().all(|v| v.is_null()) {
        anyhow::bail!("{}: neither split could be read", path.display());
    }
    if dataset == Dataset::Folder {
        if let Some(symmetry) = folder_symmetries(path)? {
            report.insert("symmetry".into(), symmetry);
        }
    }
    Ok(serde_json::Value::Object(report))
}

/// Each object's symmetry in one line, from `objects.json`: the description `render --mesh`
/// wrote (`D6, 12 rotations (found)`), else the group's size; `None` without the file.
fn folder_symmetries(path: &Path) -> Result<Option<serde_json::Value>> {
    let Some(groups) = hyperpose_data::folder::read_objects(path)? else { return Ok(None) };
    let file = path.join(hyperpose_data::folder::OBJECTS);
    let raw: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&file)?)?;
    let mut out = serde_json::Map::new();
    for (name, group) in groups {
        let described = raw.get(&name).and_then(|e| e.get("description")).and_then(|d| d.as_str()).map(String::from);
        let line = described.unwrap_or_else(|| match group.len() {
            1 => "none".into(),
            n => format!("{n} rotations"),
        });
        out.insert(name, line.into());
    }
    Ok(Some(out.into()))
}
