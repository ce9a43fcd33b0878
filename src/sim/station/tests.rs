use super::*;

#[test]
fn the_first_cube_rolls_and_the_paper_fraction_does_not() {
    // config/station.toml: seed 1, no_roll_fraction 0.004 (the paper: < 0.5 %).
    assert!(rolls(1, 0, 0, 0.004), "the first thing a new user sees is not a reinspection");
    for seed in 1..=5 {
        let n = 50_000;
        let failed = (0..n).filter(|&i| !rolls(seed, i, 0, 0.004)).count();
        // Binomial(50 000, 0.004): mean 200, sd 14.
        assert!((140..=260).contains(&failed), "seed {seed}: {failed} of {n} did not roll");
    }
    assert!((0..1000).all(|i| rolls(3, i, 0, 0.0)) && (0..1000).all(|i| !rolls(3, i, 0, 1.0)));
}

fn world(seed: u64) -> World {
    let cfg = StationConfig::default();
    World::new(SimConfig::default(), seed, 1, cfg.valve_geometry())
}

#[test]
fn a_cube_loaded_again_is_the_same_cube_and_the_population_goes_on_unchanged() {
    let mut straight = world(7);
    let specs: Vec<CubeSpec> = (1..=4).map(|p| straight.load(p).unwrap().spec.clone()).collect();
    assert_eq!(specs[3].id, "sim00004");
    // Three loaded, the second put back (on another platform), then the fourth.
    let mut w = world(7);
    for p in 1..=3 {
        w.load(p).unwrap();
    }
    let again = w.load_again(5, "sim00002").unwrap();
    assert_eq!((again.spec.clone(), again.index, again.pass), (specs[1].clone(), 1, 1));
    assert_eq!(w.load(6).unwrap().spec, specs[3], "the population's draw is not disturbed");
    // A world of a later run with the same seed draws an earlier run's cube again.
    let mut later = world(7);
    assert_eq!(later.load_again(2, "sim00004").unwrap().spec, specs[3]);
    assert!(later.load_again(2, "sim00000").is_none() && later.load_again(2, "cube9").is_none());
    assert_ne!(world(8).load_again(1, "sim00004").unwrap().spec, specs[3], "another seed, another cube");
}
