//! The calibration campaign's cubes on the simulated station (`cubeqc calibrate capture`): the
//! simulated operator places each as the instruction says.

use super::*;

impl World {
    /// The simulated operator puts calibration cube `id` on `platform` as the campaign's
    /// instruction says (`views[face - 1]`). The cube is drawn from its id (one id is the same cube
    /// every time), clean (no protrusions), and it rolls between the imaging points as it should.
    pub fn place_calibration_cube(&mut self, platform: usize, id: &str, views: [View; 6]) -> CubeSpec {
        let key = id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(&[self.seed, key, 0xCA1C]));
        let spec = CubeSpec::sample(id.to_string(), &self.cfg.population, &self.cfg.defects, &mut rng);
        let spec = CubeSpec { bumps: vec![], ..spec };
        let index = 10_000_000 + (key % 1_000_000) as usize;
        self.put(platform, SimCube { index, pass: 0, spec: spec.clone(), views, rolled: Some(true) });
        spec
    }
}
