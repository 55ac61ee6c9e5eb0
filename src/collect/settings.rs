//! What a collection runs with: the env's, profile's and `--set` layers of `[collect]` and
//! `[cpo]`, and the schedule of its dataset checkpoints.

use crate::algo::cpo::CpoConfig;
use crate::config::{self, CommandLineSettings, ConfigError};
use crate::env::MetaEnv;
use crate::nn::ComputeConfig;
use std::path::Path;

/// Checkpoints `start:end:spacing` in learner env steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    pub start: u64,
    pub end: u64,
    pub spacing: u64,
}

impl Schedule {
    /// Parses `start:end:spacing`; numbers may be written like `6e5`.
    pub fn parse(text: &str) -> Result<Schedule, String> {
        let parts: Vec<&str> = text.split(':').collect();
        let [start, end, spacing] = parts[..] else {
            return Err(format!("`{text}` is not start:end:spacing"));
        };
        let number = |s: &str| -> Result<u64, String> {
            let v: f64 = s
                .trim()
                .parse()
                .map_err(|_| format!("`{s}` in `{text}` is not a number"))?;
            if v < 0.0 || v.fract() != 0.0 || !v.is_finite() {
                return Err(format!("`{s}` in `{text}` is not a whole number of steps"));
            }
            Ok(v as u64)
        };
        let schedule = Schedule {
            start: number(start)?,
            end: number(end)?,
            spacing: number(spacing)?,
        };
        if schedule.spacing == 0 || schedule.end <= schedule.start {
            return Err(format!("`{text}` needs spacing > 0 and end > start"));
        }
        Ok(schedule)
    }

    /// Whether trajectories are saved after the epoch that brings the step count to `steps`.
    pub fn is_checkpoint(&self, steps: u64) -> bool {
        steps >= self.start && steps < self.end && (steps - self.start).is_multiple_of(self.spacing)
    }

    /// The step count of the last checkpoint (training stops there).
    pub fn last_checkpoint(&self) -> u64 {
        self.start + (self.end - 1 - self.start) / self.spacing * self.spacing
    }

    /// Number of checkpoints after a positive number of steps.
    pub fn num_checkpoints(&self, steps_per_epoch: u64) -> u64 {
        (1..=self.last_checkpoint() / steps_per_epoch)
            .filter(|e| self.is_checkpoint(e * steps_per_epoch))
            .count() as u64
    }
}

/// Everything a collection needs, resolved from the env file, the profile and the flags.
#[derive(Debug, Clone)]
pub struct CollectSettings {
    pub profile: String,
    pub cpo: CpoConfig,
    pub schedule: Schedule,
    pub schedule_text: String,
    pub trajectories: usize,
    pub seed: u64,
    /// Worker threads for the environments and the policy step's Fisher products.
    pub threads: usize,
    /// The `--set section.key=value` given, as given (part of the resume key and recorded in
    /// each dataset's schedule).
    pub set: Vec<String>,
    /// The products' instruction set (part of the resume key and recorded in each dataset's
    /// collector where it is not the default).
    pub compute: ComputeConfig,
}

#[derive(serde::Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ProfileCollect {
    schedule: Option<String>,
    trajectories: Option<usize>,
}

impl CollectSettings {
    /// The sections `collect --set` may set.
    pub const SECTIONS: [&'static str; 3] = ["collect", "cpo", ComputeConfig::SECTION];

    /// [`CollectSettings::resolve_with`] without command-line settings.
    pub fn resolve(
        meta: &MetaEnv,
        profile: &str,
        seed: u64,
        threads: usize,
    ) -> Result<Self, ConfigError> {
        Self::resolve_with(
            meta,
            profile,
            seed,
            threads,
            &CommandLineSettings::default(),
        )
    }

    /// Resolves `assets/algos/cpo.toml` < the env's `[collect]` and `[cpo]` < the profile <
    /// the command line's `--set`.
    pub fn resolve_with(
        meta: &MetaEnv,
        profile: &str,
        seed: u64,
        threads: usize,
        command_line: &CommandLineSettings,
    ) -> Result<Self, ConfigError> {
        let profile = config::Profile::load(profile)?;
        let profile_path = profile.path.clone();
        let cpo_layers = [
            (meta.spec.path.as_path(), meta.spec.overrides("cpo")),
            (profile_path.as_path(), profile.section("cpo")),
            (command_line.path(), command_line.section("cpo")),
        ];
        let (cpo, _): (CpoConfig, _) = config::layered("cpo", &cpo_layers)?;
        cpo.validate().map_err(|(key, msg)| {
            let path = config::source_of("cpo", &cpo_layers, &key);
            ConfigError::invalid(&path, format!("cpo.{key}"), msg)
        })?;
        let section = |path: &Path, table: Option<&toml::Table>| match table {
            Some(t) => config::parse_toml::<ProfileCollect>(
                path,
                &toml::to_string(t).expect("a table serialises"),
            ),
            None => Ok(ProfileCollect::default()),
        };
        let from_profile = section(&profile_path, profile.section("collect"))?;
        let given = section(command_line.path(), command_line.section("collect"))?;
        let given_path = command_line.path().to_path_buf();
        let (schedule_text, schedule_source) = match (given.schedule, from_profile.schedule) {
            (Some(s), _) => (s, given_path.clone()),
            (None, Some(s)) => (s, profile_path.clone()),
            (None, None) => (meta.spec.collect.schedule.clone(), meta.spec.path.clone()),
        };
        let schedule = Schedule::parse(&schedule_text)
            .map_err(|m| ConfigError::invalid(&schedule_source, "collect.schedule", m))?;
        let epoch = cpo.steps_per_epoch as u64;
        if schedule.start % epoch != 0 || schedule.spacing % epoch != 0 {
            return Err(ConfigError::invalid(
                &schedule_source,
                "collect.schedule",
                format!("start and spacing of `{schedule_text}` must be multiples of steps_per_epoch {epoch}"),
            ));
        }
        let (trajectories, trajectories_source) =
            match (given.trajectories, from_profile.trajectories) {
                (Some(n), _) => (n, given_path),
                (None, Some(n)) => (n, profile_path.clone()),
                (None, None) => (meta.spec.collect.trajectories, meta.spec.path.clone()),
            };
        if trajectories == 0 {
            return Err(ConfigError::invalid(
                &trajectories_source,
                "collect.trajectories",
                "must be >= 1",
            ));
        }
        Ok(CollectSettings {
            profile: profile.name,
            cpo,
            schedule,
            schedule_text,
            trajectories,
            seed,
            threads: threads.max(1),
            set: command_line.given.clone(),
            compute: ComputeConfig::resolve(command_line)?,
        })
    }

    /// Holds this process's products to `compute.isa` (refusing bf16 with portable, naming the
    /// layer of `command_line` that set it), then sets `cpo.precision` to `forced` or its
    /// config's, as [`crate::nn::Precision::effective`] resolves it under that instruction set.
    pub fn resolve_precision(
        &mut self,
        forced: Option<crate::nn::Precision>,
        command_line: &CommandLineSettings,
    ) -> Result<(), ConfigError> {
        let requested = forced.unwrap_or(self.cpo.precision);
        self.compute.apply(
            &ComputeConfig::source(command_line),
            &[("cpo.precision", requested)],
        )?;
        self.cpo.precision = requested.effective();
        Ok(())
    }

    /// Number of CPO epochs (up to the last checkpoint).
    pub fn epochs(&self) -> u64 {
        self.schedule.last_checkpoint() / self.cpo.steps_per_epoch as u64
    }
}
