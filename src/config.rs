//! The one set of options, parsed and validated the same way wherever it comes from: CLI flags
//! (`--max-size 640`), the JavaScript options object (`{ maxSize: 640 }`) and the benchmarks.
//! Each entry point turns its input into `(key, JSON value)` pairs and calls [`Config::set`].

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, Result};
use crate::features::detect::{Detection, DetectorConfig};
use crate::features::refine::RefineConfig;
use crate::geometry::{GeometryModel, Ransac};
use crate::heads::{GlobalHead, LocalHead};
use crate::matching::MatchConfig;

/// Whether a match may try synthesised views of the second photo (the `views` module): never,
/// when the first attempt is not confident or finds B turned or zoomed, or the whole schedule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViewMode {
    Fast,
    Auto,
    Thorough,
}

/// One synthesised view of a photo.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase", tag = "kind")]
pub enum View {
    /// Turned counter-clockwise on screen.
    Rotate { degrees: f64 },
    /// The network sees the photo `factor` times larger (2: twice the detail, four times the
    /// cost), then turned counter-clockwise by `degrees`.
    Zoom {
        factor: f64,
        #[serde(default)]
        degrees: f64,
    },
    /// ASIFT's tilt: stretched `t` times along the direction `degrees` counter-clockwise from x,
    /// which undoes a slant that compressed the photo that way (the network's input size then
    /// caps it). Unlike ASIFT's views, it is not left turned: these features are not
    /// rotation-invariant.
    Tilt { t: f64, degrees: f64 },
}

impl View {
    /// Why the view cannot be made, if it cannot.
    pub fn check(&self) -> std::result::Result<(), &'static str> {
        match *self {
            View::Rotate { degrees } if !degrees.is_finite() => Err("the turn must be a number of degrees"),
            View::Zoom { factor, degrees }
                if !(factor.is_finite() && (0.1..=8.0).contains(&factor) && degrees.is_finite()) =>
            {
                Err("zoom needs a factor in 0.1..=8 and a finite turn")
            }
            View::Tilt { t, degrees } if !((1.0..=16.0).contains(&t) && degrees.is_finite()) => {
                Err("a tilt needs t in 1..=16 and a finite direction")
            }
            _ => Ok(()),
        }
    }

    pub fn name(&self) -> String {
        match self {
            View::Rotate { degrees } => format!("rotate {degrees}°"),
            View::Zoom { factor, degrees: 0.0 } => format!("zoom {factor}x"),
            View::Zoom { factor, degrees } => format!("zoom {factor}x, rotate {degrees}°"),
            View::Tilt { t, degrees } => format!("tilt {t} at {degrees}°"),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DetectionKind {
    GcDad,
    Dad,
}

/// Every option of extraction, matching and verification. Field names are the JavaScript
/// names; the CLI and the benchmarks take them in kebab case (`max-size`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase", deny_unknown_fields, default)]
pub struct Config {
    /// Decoded pixels accepted, checked on the file's header before decoding.
    pub max_pixels: u64,
    pub max_size: u32,
    pub max_keypoints: usize,
    pub local_stride: usize,
    pub detection: DetectionKind,
    pub groups: usize,
    pub response_threshold: f32,
    pub edge_ratio: f32,
    pub detect_on: LocalHead,
    pub descriptor: LocalHead,
    /// Weight of block B2 (stage 3) against B3 (stage 5) in the local descriptor (teacher or
    /// student); 0.5: the paper's concatenation of the two, each unit length.
    pub b2_weight: f32,
    pub global: GlobalHead,
    pub ratio: Option<f32>,
    pub refine: bool,
    pub guided: bool,
    pub refine_radius: usize,
    pub refine_step: f32,
    pub refine_temperature: f32,
    pub refine_levels: usize,
    pub model: GeometryModel,
    pub threshold: f64,
    /// RANSAC's most iterations (it stops sooner once confident).
    pub ransac_iterations: usize,
    /// After a match judged the same place: more matches, searched where its model puts them
    /// (`crate::matching::guided`).
    pub densify: bool,
    pub views: ViewMode,
    /// Seconds the views may take after the first attempt; 0: no limit.
    pub views_budget: f64,
    /// The views to try, in order; `None`: the `views` module's schedule and its zoomed turns.
    pub views_schedule: Option<Vec<View>>,
    /// `thorough` runs its schedule at a quarter of the pixels first, then at full size only
    /// the views that did best there (the `views` module).
    pub views_coarse: bool,
}

/// Each option's name and what it does, for the CLI's help and the docs.
pub const OPTIONS: &[(&str, &str)] = &[
    (
        "maxPixels",
        "decoded pixels accepted (width x height), 1024..=268435456; larger photos are refused before decoding",
    ),
    ("maxSize", "longer side of the network input, 32..=8192 (larger photos are downscaled)"),
    ("maxKeypoints", "keypoints kept per photo, 1..=65536"),
    ("localStride", "grid of the local features: 16 (undilated), 8 (dilated, the paper's) or 4"),
    ("detection", "gc-dad (per-group L2 responses) or dad (D2-Net's channel max)"),
    ("groups", "GC-DAD channel groups, 1..=64"),
    ("responseThreshold", "minimum detection response relative to the map's mean, >= 0"),
    ("edgeRatio", "Hessian edge ratio r of the detector, > 1"),
    ("detectOn", "map the keypoints are detected on: teacher or student"),
    ("descriptor", "local descriptor: teacher (backbone stages) or student (trained, smaller)"),
    (
        "b2Weight",
        "weight of block B2 (stage 3) against B3 (stage 5) in the local descriptor (teacher or student), in [0, 1]; 0.5: the paper's concatenation",
    ),
    ("global", "global descriptor: gem (backbone stages as they are) or fpn (trained)"),
    ("ratio", "Lowe's ratio test on top of mutual nearest neighbours, in (0, 1]; null for none"),
    ("refine", "match-time refinement of the matched points on the dense maps"),
    ("guided", "second refinement with patches warped by the local affine maps of the inliers"),
    ("refineRadius", "refinement search radius in cells, 0..=4"),
    ("refineStep", "refinement candidate spacing in cells, 0.05..=1"),
    ("refineTemperature", "soft-argmax temperature at the fine levels, > 0"),
    ("refineLevels", "refinement levels, coarse first, 0..=3"),
    ("model", "geometry verified by RANSAC: fundamental or homography"),
    ("threshold", "RANSAC inlier threshold in pixels, (0, 100]"),
    ("ransacIterations", "RANSAC's most iterations, 1..=100000 (fewer: faster on pairs that fail)"),
    (
        "densify",
        "after a match judged the same place, each keypoint still unmatched looks for its match where the verified model puts it (the verdict is made before)",
    ),
    (
        "views",
        "synthesised views of the second photo (rotations, zoom, tilts): fast (none), auto (when the first match is not confident, or finds B turned or zoomed) or thorough (all)",
    ),
    ("viewsBudget", "seconds the views of one match may take, >= 0 (0: no limit)"),
    (
        "viewsSchedule",
        "the views to try, in order, as JSON ([{\"kind\": \"rotate\", \"degrees\": 90}, {\"kind\": \"zoom\", \"factor\": 2, \"degrees\": 45}, {\"kind\": \"tilt\", \"t\": 4, \"degrees\": 45}]); null: the default schedule",
    ),
    (
        "viewsCoarse",
        "thorough screens its views with both photos at 512 px first, then tries the best at full size (about a third of the time); false: every view at full size",
    ),
];

impl Default for Config {
    fn default() -> Self {
        let refine = RefineConfig::default();
        Self {
            max_pixels: crate::image::DEFAULT_MAX_PIXELS,
            max_size: 1024,
            max_keypoints: 2048,
            local_stride: 16,
            detection: DetectionKind::GcDad,
            groups: 6,
            response_threshold: 1.0,
            edge_ratio: 5.0,
            detect_on: LocalHead::Teacher,
            // The student (128-d) matched 0.044 MMA@3 below the teacher on Oxford (docs/benchmarks.md).
            descriptor: LocalHead::Teacher,
            // Chosen on held-out training photos against warped copies (MMA@3 0.709 at 0.5,
            // 0.753 at 0.1); Oxford and v_dogman agree (docs/benchmarks.md).
            b2_weight: 0.1,
            global: GlobalHead::Fpn,
            ratio: None,
            refine: true,
            guided: refine.guided,
            refine_radius: refine.radius as usize,
            refine_step: refine.step,
            refine_temperature: refine.temperature,
            refine_levels: refine.levels,
            model: GeometryModel::Fundamental,
            threshold: 3.0,
            ransac_iterations: Ransac::DEFAULT_MAX_ITERATIONS,
            densify: true,
            views: ViewMode::Fast,
            views_budget: 10.0,
            views_schedule: None,
            views_coarse: true,
        }
    }
}

/// `max-size`, `max_size` or `maxSize` -> `maxSize`.
pub fn camel_case(key: &str) -> String {
    let mut out = String::with_capacity(key.len());
    let mut upper = false;
    for ch in key.chars() {
        if ch == '-' || ch == '_' {
            upper = true;
        } else if upper {
            out.extend(ch.to_uppercase());
            upper = false;
        } else {
            out.push(ch);
        }
    }
    out
}

/// `maxSize` -> `max-size`.
pub fn kebab_case(key: &str) -> String {
    let mut out = String::with_capacity(key.len() + 4);
    for ch in key.chars() {
        if ch.is_ascii_uppercase() {
            out.push('-');
            out.push(ch.to_ascii_lowercase());
        } else {
            out.push(ch);
        }
    }
    out
}

/// A command-line value as JSON: numbers, booleans, `null` and arrays as such, anything else a
/// string.
pub fn parse_value(text: &str) -> Value {
    match serde_json::from_str::<Value>(text) {
        Ok(v @ (Value::Number(_) | Value::Bool(_) | Value::Null | Value::Array(_))) => v,
        _ => Value::String(text.to_string()),
    }
}

impl Config {
    /// Sets one option, then checks the whole configuration; on error `self` is unchanged.
    pub fn set(&mut self, key: &str, value: Value) -> Result<()> {
        let key = camel_case(key);
        if !OPTIONS.iter().any(|(k, _)| *k == key) {
            return Err(Error::InvalidOption(format!("unknown option `{}`", kebab_case(&key))));
        }
        let mut json = serde_json::to_value(&*self).map_err(|e| Error::InvalidOption(e.to_string()))?;
        json[&key] = value;
        let next: Config =
            serde_json::from_value(json).map_err(|e| Error::InvalidOption(format!("`{}`: {e}", kebab_case(&key))))?;
        next.validate()?;
        *self = next;
        Ok(())
    }

    /// [`Config::set`] for each pair, in order.
    pub fn apply<'a>(&mut self, pairs: impl IntoIterator<Item = (&'a str, Value)>) -> Result<()> {
        pairs.into_iter().try_for_each(|(k, v)| self.set(k, v))
    }

    /// `--key value` pairs of a command line (benchmarks): every `--name` that is an option
    /// takes the next argument as its value. Returns the arguments left over.
    pub fn apply_args(&mut self, args: &[String]) -> Result<Vec<String>> {
        let mut rest = Vec::new();
        let mut it = args.iter();
        while let Some(arg) = it.next() {
            let name = arg.strip_prefix("--").map(camel_case);
            match name.filter(|n| OPTIONS.iter().any(|(k, _)| k == n)) {
                Some(name) => {
                    let value = it.next().ok_or_else(|| Error::InvalidOption(format!("{arg} needs a value")))?;
                    self.set(&name, parse_value(value))?;
                }
                None => rest.push(arg.clone()),
            }
        }
        Ok(rest)
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, rule: &str, value: String| {
            Err(Error::InvalidOption(format!("`{}` is {value}; it must be {rule}", kebab_case(key))))
        };
        let finite = |v: f64| v.is_finite();
        if !(1024..=1 << 28).contains(&self.max_pixels) {
            return bad("maxPixels", "in 1024..=268435456", self.max_pixels.to_string());
        }
        if !(32..=8192).contains(&self.max_size) {
            return bad("maxSize", "in 32..=8192", self.max_size.to_string());
        }
        if !(1..=65536).contains(&self.max_keypoints) {
            return bad("maxKeypoints", "in 1..=65536", self.max_keypoints.to_string());
        }
        if ![4, 8, 16].contains(&self.local_stride) {
            return bad("localStride", "4, 8 or 16", self.local_stride.to_string());
        }
        if !(1..=64).contains(&self.groups) {
            return bad("groups", "in 1..=64", self.groups.to_string());
        }
        if !(finite(self.response_threshold as f64) && self.response_threshold >= 0.0) {
            return bad("responseThreshold", "a number >= 0", self.response_threshold.to_string());
        }
        if !(finite(self.b2_weight as f64) && (0.0..=1.0).contains(&self.b2_weight)) {
            return bad("b2Weight", "in [0, 1]", self.b2_weight.to_string());
        }
        if !(finite(self.edge_ratio as f64) && self.edge_ratio > 1.0) {
            return bad("edgeRatio", "a number > 1", self.edge_ratio.to_string());
        }
        if let Some(r) = self.ratio
            && !(finite(r as f64) && r > 0.0 && r <= 1.0)
        {
            return bad("ratio", "in (0, 1]", r.to_string());
        }
        if self.refine_radius > 4 {
            return bad("refineRadius", "in 0..=4", self.refine_radius.to_string());
        }
        if !(finite(self.refine_step as f64) && (0.05..=1.0).contains(&self.refine_step)) {
            return bad("refineStep", "in 0.05..=1", self.refine_step.to_string());
        }
        if !(finite(self.refine_temperature as f64) && self.refine_temperature > 0.0) {
            return bad("refineTemperature", "a number > 0", self.refine_temperature.to_string());
        }
        if self.refine_levels > 3 {
            return bad("refineLevels", "in 0..=3", self.refine_levels.to_string());
        }
        if !(finite(self.threshold) && self.threshold > 0.0 && self.threshold <= 100.0) {
            return bad("threshold", "in (0, 100]", self.threshold.to_string());
        }
        if !(1..=100_000).contains(&self.ransac_iterations) {
            return bad("ransacIterations", "in 1..=100000", self.ransac_iterations.to_string());
        }
        if !(finite(self.views_budget) && self.views_budget >= 0.0) {
            return bad("viewsBudget", "a number of seconds >= 0", self.views_budget.to_string());
        }
        for view in self.views_schedule.iter().flatten() {
            view.check()
                .map_err(|why| Error::InvalidOption(format!("`views-schedule`: {}: {why}", serde_json::json!(view))))?;
        }
        Ok(())
    }

    /// The squared length of each block (B2, B3) in a local descriptor.
    pub fn block_weights(&self) -> [f32; 2] {
        [self.b2_weight, 1.0 - self.b2_weight]
    }

    pub fn detector(&self) -> DetectorConfig {
        DetectorConfig {
            detection: match self.detection {
                DetectionKind::GcDad => Detection::GcDad { groups: self.groups },
                DetectionKind::Dad => Detection::Dad,
            },
            threshold: self.response_threshold,
            edge_ratio: self.edge_ratio,
            max_keypoints: self.max_keypoints,
            ..DetectorConfig::default()
        }
    }

    pub fn matching(&self) -> MatchConfig {
        let refine = self.refine.then(|| RefineConfig {
            radius: self.refine_radius as isize,
            step: self.refine_step,
            temperature: self.refine_temperature,
            levels: self.refine_levels,
            guided: self.guided,
            ..RefineConfig::default()
        });
        MatchConfig { ratio: self.ratio, refine }
    }

    pub fn ransac(&self) -> Ransac {
        Ransac { max_iterations: self.ransac_iterations, ..Ransac::new(self.model, self.threshold) }
    }

    /// A one-line summary for benchmark headers and logs.
    pub fn summary(&self) -> String {
        format!(
            "max size {}, local stride {}, {} keypoints, detection {:?} on the {:?} map, {:?} descriptor, {:?} global",
            self.max_size,
            self.local_stride,
            self.max_keypoints,
            self.detection,
            self.detect_on,
            self.descriptor,
            self.global
        )
        .to_lowercase()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_field_is_a_documented_option() {
        let json = serde_json::to_value(Config::default()).unwrap();
        let mut fields: Vec<_> = json.as_object().unwrap().keys().cloned().collect();
        let mut names: Vec<_> = OPTIONS.iter().map(|(k, _)| k.to_string()).collect();
        fields.sort();
        names.sort();
        assert_eq!(fields, names);
        Config::default().validate().unwrap();
    }

    #[test]
    fn the_typescript_types_and_the_options_page_list_every_option() {
        let web = include_str!("web/types.d.ts");
        let start = web.find("export interface Options {").expect("the Options interface");
        let types = &web[start..start + web[start..].find("\n}").expect("its end")];
        let readme = include_str!("../docs/options.md");
        for (name, _) in OPTIONS {
            assert!(types.contains(&format!("  {name}?:")), "{name} is missing from the TypeScript Options");
            assert!(readme.contains(&format!("`--{}`", kebab_case(name))), "{name} is missing from docs/options.md");
        }
    }

    #[test]
    fn a_schedule_of_views_is_parsed_and_checked() {
        let mut c = Config::default();
        c.set("views-schedule", parse_value(r#"[{"kind": "rotate", "degrees": 90}, {"kind": "zoom", "factor": 2}]"#))
            .unwrap();
        let views = c.views_schedule.clone().unwrap();
        assert_eq!(views[1], View::Zoom { factor: 2.0, degrees: 0.0 });
        let e = c.set("viewsSchedule", parse_value(r#"[{"kind": "tilt", "t": 40, "degrees": 0}]"#)).unwrap_err();
        assert!(e.to_string().contains("t in 1..=16"), "{e}");
        assert!(c.set("viewsSchedule", parse_value(r#"[{"kind": "spin"}]"#)).is_err());
        assert_eq!(c.views_schedule, Some(views), "a failing set leaves the config as it was");
    }

    #[test]
    fn names_convert_between_cases() {
        assert_eq!(camel_case("max-keypoints"), "maxKeypoints");
        assert_eq!(camel_case("max_keypoints"), "maxKeypoints");
        assert_eq!(camel_case("maxKeypoints"), "maxKeypoints");
        assert_eq!(kebab_case("refineTemperature"), "refine-temperature");
    }

    #[test]
    fn set_parses_and_validates_and_keeps_the_old_value_on_error() {
        let mut c = Config::default();
        c.set("max-size", parse_value("640")).unwrap();
        c.set("model", parse_value("homography")).unwrap();
        c.set("ratio", parse_value("0.8")).unwrap();
        assert_eq!((c.max_size, c.model, c.ratio), (640, GeometryModel::Homography, Some(0.8)));
        c.set("ratio", parse_value("null")).unwrap();
        assert_eq!(c.ratio, None);
        for (key, value) in [
            ("maxKeypoints", "0"),
            ("localStride", "3"),
            ("maxSize", "-1"),
            ("maxSize", "big"),
            ("ratio", "2"),
            ("threshold", "0"),
            ("ransacIterations", "0"),
            ("b2Weight", "1.5"),
            ("edgeRatio", "1"),
            ("groups", "0"),
            ("descriptor", "sift"),
            ("detection", "harris"),
            ("colour", "red"),
        ] {
            let before = c.clone();
            let err = c.set(key, parse_value(value)).unwrap_err().to_string();
            assert!(err.contains(&kebab_case(&camel_case(key))), "{key}={value}: {err}");
            assert_eq!(c, before, "{key}={value} must leave the config unchanged");
        }
        // NaN is not JSON: it arrives as a string and is refused as one.
        assert!(c.set("threshold", parse_value("NaN")).is_err());
    }

    #[test]
    fn args_take_options_and_leave_the_rest() {
        let mut c = Config::default();
        let args: Vec<String> =
            ["--max-size", "512", "--per-pair", "--descriptor", "teacher"].iter().map(|s| s.to_string()).collect();
        let rest = c.apply_args(&args).unwrap();
        assert_eq!(rest, vec!["--per-pair".to_string()]);
        assert_eq!((c.max_size, c.descriptor), (512, LocalHead::Teacher));
        assert!(c.apply_args(&["--max-size".to_string()]).is_err());
    }
}
