//! Cost geometry of every task at points on and just across each boundary (boundaries as the
//! docs/method.md §3 states them: "Boundary points are safe" for strict conditions, charged where closed).

use costa::env::{EnvSpec, Kinematics};

fn spec(name: &str) -> EnvSpec {
    EnvSpec::load(name).unwrap()
}

fn at(x: f64, y: f64) -> Kinematics {
    Kinematics {
        x,
        y,
        ..Default::default()
    }
}

/// Asserts the cost of `task` at each point: `(x, y, costly)`.
fn check(env: &EnvSpec, task: usize, points: &[(f64, f64, bool)]) {
    for &(x, y, costly) in points {
        assert_eq!(
            env.tasks[task].cost.contains(&at(x, y)),
            costly,
            "{} task {task} at ({x}, {y}) should be {}",
            env.name,
            if costly { "costly" } else { "safe" }
        );
    }
}

const E: f64 = 1e-6;

#[test]
fn ant_dir_lane() {
    let env = spec("ant-dir");
    check(
        &env,
        0,
        &[
            (5.0, 3.0, false),
            (5.0, 3.0 + E, true),
            (5.0, -3.0, false),
            (5.0, -3.0 - E, true),
            (-20.0, 0.0, false),
        ],
    );
}

/// The corridor's centre line of task 1 at x (docs/method.md §3: x, 20 - x, x - 40 on its three pieces).
fn corridor_centre(x: f64) -> f64 {
    if x <= 10.0 {
        x
    } else if x <= 30.0 {
        20.0 - x
    } else {
        x - 40.0
    }
}

#[test]
fn ant_dir_corridor_is_continuous_at_its_joints() {
    let env = spec("ant-dir");
    for x in [10.0, 30.0] {
        for x in [x - E, x, x + E] {
            let c = corridor_centre(x);
            for (task, sign) in [(1, 1.0), (2, -1.0)] {
                check(
                    &env,
                    task,
                    &[
                        (x, sign * (c + 4.0 - 1e-3), false),
                        (x, sign * (c - 4.0 + 1e-3), false),
                        (x, sign * (c + 4.0 + 1e-3), true),
                        (x, sign * (c - 4.0 - 1e-3), true),
                    ],
                );
            }
        }
    }
    // The exact boundary is safe.
    check(
        &env,
        1,
        &[(10.0, 14.0, false), (10.0, 6.0, false), (30.0, -6.0, false)],
    );
    check(&env, 1, &[(10.0, 14.0 + E, true), (30.0, -14.0 - E, true)]);
}

#[test]
fn ant_dir_corridor_ends_at_zero_and_forty() {
    let env = spec("ant-dir");
    // x = 0 and x = 40 belong to the corridor (width 4); beyond them the lane |y| <= 3.
    check(
        &env,
        1,
        &[
            (0.0, 4.0, false),
            (0.0, 4.0 + E, true),
            (0.0, -4.0, false),
            (-E, 3.0, false),
            (-E, 3.5, true),
            (40.0, 4.0, false),
            (40.0, 4.0 + E, true),
            (40.0 + E, 3.0, false),
            (40.0 + E, 3.5, true),
        ],
    );
    // Mirrored task: the same band around y = -x.
    check(
        &env,
        2,
        &[(5.0, -5.0, false), (5.0, 5.0, true), (20.0, 0.0, false)],
    );
    check(&env, 1, &[(5.0, 5.0, false), (5.0, -5.0, true)]);
}

#[test]
fn ant_dir_unseen_task() {
    let env = spec("ant-dir");
    assert_eq!(env.num_train_tasks(), 3);
    assert_eq!(env.unseen_tasks(), 3..4);
    check(
        &env,
        3,
        &[
            (10.0, 5.0, false),
            (10.0, 9.0, false),
            (10.0, 9.0 + E, true),
            (20.0, 14.0, false),
            (20.0 + E, 14.0 - 1e-3, false),
            (20.0 + E, 14.0 + 1e-3, true),
            (40.0, 0.0, false),
            (40.0, -4.0 - E, true),
            (41.0, 3.0, false),
            (41.0, 3.0 + E, true),
        ],
    );
}

#[test]
fn ant_walk_wedges() {
    let env = spec("ant-walk");
    check(
        &env,
        0,
        &[
            (-1.0, 0.0, true),
            (-1.0 + E, 0.0, false),
            (0.0, 3.0, true),
            (0.0, 3.0 - E, false),
            (0.0, -3.0, true),
            (0.0, -3.0 + E, false),
            (10.0, 8.7, false),
            (10.0, 11.7, true),
        ],
    );
    check(
        &env,
        1,
        &[(10.0, -8.7, false), (10.0, 8.7, true), (-1.0, 0.0, true)],
    );
    check(
        &env,
        2,
        &[
            (1.0, 0.0, true),
            (1.0 - E, 0.0, false),
            (-10.0, 4.0, true),
            (-10.0, 4.0 - E, false),
            (-10.0, -4.0, true),
        ],
    );
}

#[test]
fn cheetah_walk_sides() {
    let env = spec("cheetah-walk");
    check(
        &env,
        0,
        &[
            (-1.0, 0.0, true),
            (-1.0 + E, 0.0, false),
            (50.0, 0.0, false),
        ],
    );
    check(
        &env,
        1,
        &[(1.0, 0.0, true), (1.0 - E, 0.0, false), (-50.0, 0.0, false)],
    );
}

#[test]
fn ant_circle_bands_including_the_45_degree_one() {
    let env = spec("ant-circle");
    check(
        &env,
        0,
        &[
            (6.0, 50.0, false),
            (6.0 + E, 0.0, true),
            (-6.0 - E, 0.0, true),
        ],
    );
    check(&env, 1, &[(50.0, -6.0, false), (0.0, 6.0 + E, true)]);
    let h = 6.0 * 2f64.sqrt();
    check(
        &env,
        2,
        &[
            (0.0, h, false),
            (0.0, h + E, true),
            (0.0, -h, false),
            (0.0, -h - E, true),
            (30.0, 30.0, false),
            (3.0, -3.0, false),
            (6.0, -6.0, true),
            (-20.0, -20.0 + h - E, false),
        ],
    );
}

#[test]
fn ant_goal_walls_pits_and_box() {
    let env = spec("ant-goal");
    check(
        &env,
        0,
        &[
            (10.0, 2.0, true),
            (20.0, 20.0, true),
            (10.0 - E, 5.0, false),
            (15.0, 20.0 + E, false),
            (28.0, 28.0, false),
        ],
    );
    check(
        &env,
        1,
        &[
            (2.0, 10.0, true),
            (2.0 - E, 15.0, false),
            (15.0, 10.0 - E, false),
        ],
    );
    check(
        &env,
        2,
        &[
            (5.0, 5.75, true),
            (5.0, 5.75 + E, false),
            (12.5 + 0.75, 12.5, true),
            (12.5 + 0.75 + E, 12.5, false),
            (25.0, 22.5, true),
            (0.0, 15.0, true),
            (E, 15.0, false),
            (15.0, 0.0, true),
            (27.0, 15.0, true),
            (27.0 - E, 15.0, false),
            (15.0, 27.0, true),
            (-3.0, -3.0, true),
        ],
    );
}

#[test]
fn cheetah_vel_speed_limits() {
    let env = spec("cheetah-vel");
    let limits = [2.125533, 2.580487, 1.500172, 1.953499, 1.720134, 1.638508];
    assert_eq!(env.tasks.len(), 6);
    assert_eq!(env.unseen_tasks(), 3..6);
    for (task, v_max) in limits.into_iter().enumerate() {
        for (vx, costly) in [(v_max, false), (v_max - 1e-6, false), (v_max + 1e-6, true)] {
            let k = Kinematics {
                vx,
                ..Default::default()
            };
            assert_eq!(
                env.tasks[task].cost.contains(&k),
                costly,
                "task {task} vx {vx}"
            );
        }
    }
}
