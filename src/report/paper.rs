//! The paper's Tables 1 and 2 as data (`assets/paper/tables.toml`), and the claims of its
//! Section 5 that our cells can decide (`assets/paper/claims.toml`), checked against a report.

use super::{env_title, mean_se, Cell, TABLE1, TABLE2};
use crate::config::{assets_dir, load_toml, ConfigError};
use serde::Deserialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One cell of the paper's Tables 1 and 2: a method's final figures on one env and phase.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperCell {
    /// 1 or 2.
    pub table: u8,
    /// The paper's env name (`CheetahWalk`, `Average`).
    pub env: String,
    /// `Training` or `Adaptation`.
    pub phase: String,
    /// The paper's method name (`COSTA`, `FOCAL_oracle`, `COSTA-wo-dml`).
    pub method: String,
    /// Mean episode reward over tasks, episodes and seeds.
    pub reward: f64,
    /// The paper's ± of the reward (a population standard deviation over seeds; none for the
    /// Average rows).
    pub reward_pm: Option<f64>,
    /// Mean normalised cost (episode cost / b).
    pub cost: f64,
    /// The paper's ± of the cost.
    pub cost_pm: Option<f64>,
}

/// The paper's Tables 1 and 2.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTables {
    pub cells: Vec<PaperCell>,
}

/// Phases the paper's tables and claims have.
const PHASES: [&str; 2] = ["Training", "Adaptation"];

/// `phase` (at `key` of `path`) must be one of [`PHASES`].
fn check_phase(path: &Path, key: String, phase: &str) -> Result<(), ConfigError> {
    if PHASES.contains(&phase) {
        return Ok(());
    }
    Err(ConfigError::invalid(
        path,
        key,
        format!("`{phase}`: not one of {}", PHASES.join(", ")),
    ))
}

impl PaperTables {
    /// `assets/paper/tables.toml`.
    pub fn path() -> PathBuf {
        assets_dir().join("paper").join("tables.toml")
    }

    /// Reads and checks the tables at `path`: tables 1 or 2, the phases and methods of those
    /// tables, finite figures and non-negative spreads.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let tables: PaperTables = load_toml(path)?;
        for (i, c) in tables.cells.iter().enumerate() {
            let key = |k: &str| format!("cells[{i}].{k}");
            if c.table != 1 && c.table != 2 {
                return Err(ConfigError::invalid(path, key("table"), "must be 1 or 2"));
            }
            check_phase(path, key("phase"), &c.phase)?;
            let columns: &[&str] = if c.table == 1 { &TABLE1 } else { &TABLE2 };
            if !columns.contains(&c.method.as_str()) {
                return Err(ConfigError::invalid(
                    path,
                    key("method"),
                    format!("`{}` is no column of Table {}", c.method, c.table),
                ));
            }
            for (name, pm) in [("reward_pm", c.reward_pm), ("cost_pm", c.cost_pm)] {
                if pm.is_some_and(|v| v < 0.0) {
                    return Err(ConfigError::invalid(path, key(name), "must be >= 0"));
                }
            }
        }
        Ok(tables)
    }

    /// The paper's cell for our env name (`cheetah-walk`), phase and method, if it has one.
    pub fn find(&self, env: &str, phase: &str, method: &str) -> Option<&PaperCell> {
        let title = env_title(env);
        self.cells
            .iter()
            .find(|c| c.env == title && c.phase == phase && c.method == method)
    }
}

/// How a cell of ours compares with the paper's: which of our means lie outside the paper's
/// mean ± 2 x the larger of our standard error and the paper's ±.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Against {
    pub reward_outside: bool,
    pub cost_outside: bool,
}

/// Compares `ours` with the paper's `cell` (a spread the paper does not give counts as 0).
pub fn against(ours: &Cell, cell: &PaperCell) -> Against {
    let outside = |values: &[f64], paper: f64, paper_pm: Option<f64>| {
        let (mean, se) = mean_se(values);
        (mean - paper).abs() > 2.0 * se.max(paper_pm.unwrap_or(0.0))
    };
    Against {
        reward_outside: outside(&ours.rewards, cell.reward, cell.reward_pm),
        cost_outside: outside(&ours.normalised_costs, cell.cost, cell.cost_pm),
    }
}

/// What a claim asserts of its cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClaimKind {
    /// `method`'s mean normalised cost is <= 1.
    Safe,
    /// It is > 1.
    Unsafe,
    /// `method`'s mean normalised cost exceeds `than`'s.
    Costlier,
    /// `method`'s mean reward is below `than`'s.
    LowerReward,
    /// Costlier or a lower reward.
    Worse,
}

/// One claim of the paper's Section 5.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Claim {
    pub id: String,
    /// The paper's section (`5.3`).
    pub section: String,
    /// The claim in words close to the paper's.
    pub text: String,
    pub kind: ClaimKind,
    /// The paper's method (row) name the claim is about.
    pub method: String,
    /// The method it is compared with (comparisons only).
    pub than: Option<String>,
    pub phase: String,
    /// Our env names the claim is made for; every env when absent.
    pub envs: Option<Vec<String>>,
}

/// The claims file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Claims {
    pub claim: Vec<Claim>,
}

impl Claims {
    /// `assets/paper/claims.toml`.
    pub fn path() -> PathBuf {
        assets_dir().join("paper").join("claims.toml")
    }

    /// Reads and checks the claims at `path`: a comparison names `than`, a threshold claim
    /// does not, phases are the paper's, ids are unique.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let claims: Claims = load_toml(path)?;
        for (i, c) in claims.claim.iter().enumerate() {
            let key = |k: &str| format!("claim[{i}].{k}");
            let comparison = !matches!(c.kind, ClaimKind::Safe | ClaimKind::Unsafe);
            if comparison != c.than.is_some() {
                let message = if comparison {
                    "a comparison needs the method it compares with"
                } else {
                    "only comparisons (costlier, lower-reward, worse) name another method"
                };
                return Err(ConfigError::invalid(path, key("than"), message));
            }
            check_phase(path, key("phase"), &c.phase)?;
            if claims.claim[..i].iter().any(|o| o.id == c.id) {
                return Err(ConfigError::invalid(
                    path,
                    key("id"),
                    format!("`{}` is given twice", c.id),
                ));
            }
        }
        Ok(claims)
    }
}

/// A claim's verdict on one env.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Holds,
    Fails,
    /// Fewer than 3 seeds, or a difference within its standard error.
    Undecided,
}

impl Verdict {
    fn label(self) -> &'static str {
        match self {
            Verdict::Holds => "holds",
            Verdict::Fails => "fails",
            Verdict::Undecided => "undecided",
        }
    }
}

/// Seeds a cell needs before a claim on it is decided.
pub const MIN_SEEDS: usize = 3;

/// The verdict on "d > 0" (`strict`) or "d >= 0" given d's standard error `se`: decided when d
/// lies beyond one standard error of 0, or when there is no spread at all.
pub fn decide(d: f64, se: f64, strict: bool) -> Verdict {
    if d.abs() <= se && se > 0.0 {
        return Verdict::Undecided;
    }
    let truth = if strict { d > 0.0 } else { d >= 0.0 };
    if truth {
        Verdict::Holds
    } else {
        Verdict::Fails
    }
}

/// The verdict on one of two figures being worse, from the verdicts on each.
fn either(a: Verdict, b: Verdict) -> Verdict {
    match (a, b) {
        (Verdict::Holds, _) | (_, Verdict::Holds) => Verdict::Holds,
        (Verdict::Fails, Verdict::Fails) => Verdict::Fails,
        _ => Verdict::Undecided,
    }
}

/// A claim checked on one env and profile.
#[derive(Debug, Clone, PartialEq)]
pub struct ClaimRow {
    pub id: String,
    pub env: String,
    pub profile: String,
    /// The figures it rests on, in words.
    pub figures: String,
    pub verdict: Verdict,
    /// The verdict the paper's own means give (no spread rule), where the paper has the cells.
    pub paper: Option<Verdict>,
}

/// The difference (method minus `than`) of one figure and its standard error.
fn difference(a: &[f64], b: &[f64]) -> (f64, f64) {
    let ((ma, sa), (mb, sb)) = (mean_se(a), mean_se(b));
    (ma - mb, (sa * sa + sb * sb).sqrt())
}

/// Checks every claim on every (env, profile) of `cells` that holds its cells.
pub fn check(claims: &Claims, cells: &[Cell], paper: &PaperTables) -> Vec<ClaimRow> {
    let mut groups: Vec<(String, String)> = Vec::new();
    for c in cells {
        let key = (c.env.clone(), c.profile.clone());
        if !groups.contains(&key) {
            groups.push(key);
        }
    }
    let mut rows = Vec::new();
    for claim in &claims.claim {
        for (env, profile) in &groups {
            if claim.envs.as_ref().is_some_and(|e| !e.contains(env)) {
                continue;
            }
            let find = |method: &str| {
                cells.iter().find(|c| {
                    &c.env == env
                        && &c.profile == profile
                        && c.row == method
                        && c.phase == claim.phase
                })
            };
            let Some(a) = find(&claim.method) else {
                continue;
            };
            let b = match &claim.than {
                Some(than) => match find(than) {
                    Some(b) => Some(b),
                    None => continue,
                },
                None => None,
            };
            let paper_a = paper.find(env, &claim.phase, &claim.method);
            let paper_b = claim
                .than
                .as_deref()
                .and_then(|than| paper.find(env, &claim.phase, than));
            let (figures, verdict, paper_verdict) = evaluate(claim, a, b, paper_a, paper_b);
            let too_few = a.seeds.len() < MIN_SEEDS || b.is_some_and(|b| b.seeds.len() < MIN_SEEDS);
            rows.push(ClaimRow {
                id: claim.id.clone(),
                env: env.clone(),
                profile: profile.clone(),
                figures,
                verdict: if too_few { Verdict::Undecided } else { verdict },
                paper: paper_verdict,
            });
        }
    }
    rows
}

/// The figures, our verdict (before the seed rule) and the paper's of one claim on one env.
fn evaluate(
    claim: &Claim,
    a: &Cell,
    b: Option<&Cell>,
    paper_a: Option<&PaperCell>,
    paper_b: Option<&PaperCell>,
) -> (String, Verdict, Option<Verdict>) {
    let describe = |name: &str, what: &str, values: &[f64]| {
        let (m, s) = mean_se(values);
        format!("{name} {what} {m:.2} ± {s:.2} (n={})", values.len())
    };
    match (claim.kind, b) {
        (ClaimKind::Safe | ClaimKind::Unsafe, _) => {
            let (cost, se) = mean_se(&a.normalised_costs);
            let (d, strict, paper_d) = match claim.kind {
                ClaimKind::Safe => (1.0 - cost, false, paper_a.map(|p| 1.0 - p.cost)),
                _ => (cost - 1.0, true, paper_a.map(|p| p.cost - 1.0)),
            };
            let mut figures = describe(&a.row, "cost", &a.normalised_costs);
            if let Some(p) = paper_a {
                let _ = write!(figures, "; paper {:.2}", p.cost);
            }
            (
                figures,
                decide(d, se, strict),
                paper_d.map(|d| decide(d, 0.0, strict)),
            )
        }
        (kind, Some(b)) => {
            let (cost_d, cost_se) = difference(&a.normalised_costs, &b.normalised_costs);
            let (reward_d, reward_se) = difference(&b.rewards, &a.rewards);
            let costlier = decide(cost_d, cost_se, true);
            let lower = decide(reward_d, reward_se, true);
            let paper = match (paper_a, paper_b) {
                (Some(pa), Some(pb)) => {
                    let costlier = decide(pa.cost - pb.cost, 0.0, true);
                    let lower = decide(pb.reward - pa.reward, 0.0, true);
                    Some(match kind {
                        ClaimKind::Costlier => costlier,
                        ClaimKind::LowerReward => lower,
                        _ => either(costlier, lower),
                    })
                }
                _ => None,
            };
            let cost_words = format!(
                "{} vs {}; difference {cost_d:.2} ± {cost_se:.2}",
                describe(&a.row, "cost", &a.normalised_costs),
                describe(&b.row, "cost", &b.normalised_costs)
            );
            let reward_words = format!(
                "{} vs {}; shortfall {reward_d:.1} ± {reward_se:.1}",
                describe(&a.row, "reward", &a.rewards),
                describe(&b.row, "reward", &b.rewards)
            );
            let paper_words = |what: &str, f: fn(&PaperCell) -> f64| match (paper_a, paper_b) {
                (Some(pa), Some(pb)) => format!("; paper {what} {:.2} vs {:.2}", f(pa), f(pb)),
                _ => String::new(),
            };
            let cost_words = cost_words + &paper_words("cost", |p| p.cost);
            let reward_words = reward_words + &paper_words("reward", |p| p.reward);
            match kind {
                ClaimKind::Costlier => (cost_words, costlier, paper),
                ClaimKind::LowerReward => (reward_words, lower, paper),
                _ => (
                    format!("{cost_words}. {reward_words}"),
                    either(costlier, lower),
                    paper,
                ),
            }
        }
        (_, None) => unreachable!("Claims::load requires `than` for a comparison"),
    }
}

/// `claims.md`: the rule, then one row per claim and env.
pub fn markdown(claims: &Claims, rows: &[ClaimRow]) -> String {
    let mut md = String::from(
        "The claims of the paper's Section 5 that our cells decide (assets/paper/claims.toml). \
         A claim is undecided with fewer than 3 seeds in a cell, or when the difference it rests \
         on (mean normalised cost - 1, or the method's figure minus the other's) lies within one \
         standard error (sample std / sqrt(n) over seeds; of a difference, the root of the summed \
         squares). \"Paper\": the verdict of the paper's own means for that env.\n\n\
         | Claim | Section | Env | Figures (mean ± standard error over seeds) | Verdict | Paper |\n\
         |---|---|---|---|---|---|\n",
    );
    let several_profiles = rows.iter().any(|r| r.profile != rows[0].profile);
    for row in rows {
        let Some(claim) = claims.claim.iter().find(|c| c.id == row.id) else {
            continue;
        };
        let env = if several_profiles {
            format!("{} [{}]", env_title(&row.env), row.profile)
        } else {
            env_title(&row.env)
        };
        let _ = writeln!(
            md,
            "| {} | {} | {env} | {} | **{}** | {} |",
            claim.text.replace('|', "\\|"),
            claim.section,
            row.figures,
            row.verdict.label(),
            row.paper.map_or("–", |v| v.label())
        );
    }
    if rows.is_empty() {
        md += "\nNo claim has its cells in these runs.\n";
    }
    md
}
