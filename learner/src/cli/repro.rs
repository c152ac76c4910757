//! `prc-learner repro record|check`: the content hashes of a directory of outputs (wall times and
//! what else two runs of one command may write differently left out, `prc_common::repro`), written to
//! a file or compared with one, so that a second person can see whether their build on their machine
//! reproduces ours (`results/repro/`).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use prc_common::output::{self, Existing};
use prc_common::repro::{Manifest, compare, manifest};

use super::Verdict;

#[derive(Debug, clap::Subcommand)]
pub enum ReproCommand {
    /// Write the content hashes of DIR's outputs to --out (JSON).
    Record {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Replace --out if it exists.
        #[arg(long)]
        force: bool,
    },
    /// Compare DIR's outputs with the hashes in FILE: exit 0 when every one matches, 1 naming the
    /// differences (the first one first).
    Check { dir: PathBuf, file: PathBuf },
}

pub fn run(cmd: &ReproCommand) -> Result<Verdict> {
    match cmd {
        ReproCommand::Record { dir, out, force } => {
            let m = manifest(dir)?;
            if m.files.is_empty() {
                bail!("{}: no output files to record", dir.display());
            }
            let existing = if *force {
                Existing::Replace
            } else {
                Existing::Refuse
            };
            output::check_file(out, existing, &[dir.as_path()])?;
            let text = serde_json::to_string_pretty(&m)? + "\n";
            output::write_file(out, existing, text.as_bytes())?;
            println!(
                "recorded {} files of {} in {}",
                m.files.len(),
                dir.display(),
                out.display()
            );
            Ok(Verdict::Pass)
        }
        ReproCommand::Check { dir, file } => {
            let bytes = prc_common::input::read(file)
                .map_err(|e| anyhow::anyhow!("{}: {}", file.display(), e.reason()))?;
            let want: Manifest = serde_json::from_slice(&bytes).with_context(|| {
                format!(
                    "{}: not a manifest of `prc-learner repro record`",
                    file.display()
                )
            })?;
            let got = manifest(dir)?;
            let differences = compare(&want, &got);
            if differences.is_empty() {
                println!(
                    "all {} files of {} match {}",
                    want.files.len(),
                    dir.display(),
                    file.display()
                );
                return Ok(Verdict::Pass);
            }
            println!(
                "{} of {} files differ from {} (first: {})",
                differences.len(),
                want.files.len().max(got.files.len()),
                file.display(),
                differences[0]
            );
            for d in &differences {
                println!("  {d}");
            }
            Ok(Verdict::Mismatch)
        }
    }
}
