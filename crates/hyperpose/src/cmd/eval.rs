//! `hyperpose eval`.

use anyhow::{bail, Context, Result};
use hyperpose_workflows::eval::{evaluate, EvalRequest};
use std::path::PathBuf;

/// Evaluate a trained run: log likelihood, spread, Acc@15, Acc@30 and median error per shape.
/// The flags are the library's request (`hyperpose_workflows::eval::EvalRequest`), but for
/// `--plots DIR N`, whose two values the request holds parsed.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub request: EvalRequest,
    /// Draw the first N evaluated images with their densities and annotations into DIR
    /// (`DIR/0000-cube.png`, …): `--plots DIR N`.
    #[arg(long, num_args = 2, value_names = ["DIR", "N"])]
    pub plots: Vec<String>,
}

/// `--plots DIR N`: the folder and how many images to draw.
fn parse_plots(values: &[String]) -> Result<Option<(PathBuf, usize)>> {
    match values {
        [] => Ok(None),
        [dir, n] => {
            let n: usize = n.parse().with_context(|| format!("--plots DIR N: N must be a whole number, got `{n}`"))?;
            Ok(Some((PathBuf::from(dir), n)))
        }
        _ => bail!("--plots takes a folder and a count: --plots DIR N"),
    }
}

/// Evaluates, then prints the table unless quiet.
pub fn run(a: Args) -> Result<()> {
    let request = EvalRequest { plots: parse_plots(&a.plots)?, ..a.request };
    let e = evaluate(&request)?;
    if !request.quiet {
        print!("{}", e.report.markdown());
        let views = match &e.turned_views_deg {
            Some(a) => format!(
                ", the density averaged over {} views turned by {}°",
                a.len(),
                a.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")
            ),
            None => String::new(),
        };
        println!(
            "\n{} images, grid level {} ({} rotations), log likelihood: {}{views}; {:.1} s; wrote {}",
            e.images,
            request.grid_level,
            e.grid_size,
            hyperpose_metrics::LikelihoodMode::from(request.likelihood),
            e.seconds,
            request.out.display()
        );
    }
    Ok(())
}
