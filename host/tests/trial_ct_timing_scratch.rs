#[test]
fn timing() {
    use navi::workflow::ct_trial::*;
    let cfg = CtTrialConfig::thesis(Strategy::TouchProbe, 2.0, 1, 1);
    let spec = phantom_spec(&cfg, 5);
    let t = std::time::Instant::now();
    let (v, _truth) = navi_ct::phantom::generate(&spec).unwrap();
    eprintln!("generate {:?}", t.elapsed());
    let t = std::time::Instant::now();
    let m = navi_ct::markers::find_markers(&v, &navi_ct::markers::MarkerParams::new(12.0)).unwrap();
    eprintln!("find {:?} {}", t.elapsed(), m.len());
}
