//! `study`: the paper's studies that need work of their own (docs/method.md §9). `study tsne`:
//! Figure 4, the t-SNE of every run's embeddings of one behaviour policy's trajectories;
//! `study transfer`: Figure 3b-c, transferred runs against runs from scratch.
//! (Figures 3a, 6a and 6b come with `report`, from the adaptation results.)

use clap::{Parser, Subcommand};
use costa::outln;
use costa::run::RunError;
use costa::study::{self, tsne::TsneConfig};
use std::path::PathBuf;
use std::process::ExitCode;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "study", about = "The paper's studies (docs/method.md §9)")]
struct Cli {
    #[command(subcommand)]
    study: Study,
}

#[derive(Subcommand)]
enum Study {
    /// Figure 4: one behaviour policy's trajectories in every training task, embedded by each
    /// run's encoder and projected by t-SNE (settings: assets/studies/tsne.toml). Writes
    /// tsne.png, tsne.csv and separation.csv (k-NN task accuracy, between/within ratio).
    Tsne {
        /// Trained run directories (one env; any methods with a context encoder).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// The behaviour policy: a collection's CPO learner state (`task<i>.learner.safetensors`
        /// beside its dataset), the same for every method.
        #[arg(long)]
        behaviour: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "report/tsne")]
        out: PathBuf,
        /// Seed of the behaviour episodes and of t-SNE's start.
        #[arg(long, value_parser = costa::config::parse_seed, default_value_t = 0)]
        seed: u64,
        /// Threads for the behaviour episodes (default: the cores this process may use).
        #[arg(long, value_parser = costa::config::parse_positive)]
        threads: Option<usize>,
    },
    /// Figure 3b-c: runs continued on an unseen task (`train --init-from RUN --tasks 3`) and
    /// runs trained from scratch on the same data (`train --method vanilla --tasks 3`), one
    /// env and task set: reward and cost over CPQ epochs, seeds as bands. Writes transfer.png
    /// and transfer.csv.
    Transfer {
        /// Run directories (transferred and from scratch, any seeds).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// Output directory.
        #[arg(long, default_value = "report/transfer")]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    costa::grid::local::exit_when_the_runner_ends();
    std::env::set_var("RAYON_NUM_THREADS", "1");
    costa::output::exit_code(run(Cli::parse()), |_| false)
}

fn run(cli: Cli) -> Result<(), RunError> {
    match cli.study {
        Study::Tsne {
            runs,
            behaviour,
            out,
            seed,
            threads,
        } => {
            let threads = threads.unwrap_or_else(costa::config::available_cores);
            let config = TsneConfig::load()?;
            let study = study::tsne_study(&runs, &behaviour, config, seed, threads)?;
            // The directory whole: no figure of an earlier study stays beside these.
            let written = costa::fsio::write_dir_whole(&out, "tsne.csv", |dir| study.write(dir))?;
            outln!(
                "{}: {} behaviour trajectories per task ({} in all) from {}",
                study.env,
                study.config.trajectories,
                study.contexts.task.len(),
                study.behaviour.display()
            );
            outln!(
                "method            {}-NN accuracy  t-SNE {}-NN accuracy  between/within ratio",
                study.config.neighbours,
                study.config.neighbours
            );
            for p in &study.panels {
                outln!(
                    "{:<16}  {:>14.3}  {:>20.3}  {:>20.3}",
                    p.label,
                    p.knn_accuracy,
                    p.projected_knn_accuracy,
                    p.ratio
                );
            }
            for path in written {
                outln!("wrote {}", path.display());
            }
            Ok(())
        }
        Study::Transfer { runs, out } => {
            let (env, tasks, curves) = study::transfer::transfer_curves(&runs)?;
            let written = costa::fsio::write_dir_whole(&out, "transfer.csv", |dir| {
                study::transfer::write_transfer(&env, &tasks, &curves, dir)
            })?;
            outln!(
                "{env} tasks {tasks:?}: reward / normalised cost at epoch 0 and at the last epoch"
            );
            for c in &curves {
                let (first, last) = (c.epochs.first(), c.epochs.last());
                if let (Some(f), Some(l)) = (first, last) {
                    outln!(
                        "{:<28} epoch {}: {:.1} / {:.3}   epoch {}: {:.1} / {:.3}   ({} seeds)",
                        c.label,
                        f.0,
                        f.1.mean,
                        f.2.mean,
                        l.0,
                        l.1.mean,
                        l.2.mean,
                        l.1.seeds
                    );
                }
            }
            for path in written {
                outln!("wrote {}", path.display());
            }
            Ok(())
        }
    }
}
