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

/// Inliers at which a match needs no synthesised view: unrelated photos reach 20-30 with the
/// fundamental matrix (the `views` module; the page's "Try harder" below it).
pub const CONFIDENT_INLIERS: usize = 50;
/// `thorough`'s coarse pass runs at this size (or the network's input, if smaller): half the
/// default input, a quarter of its pixels.
pub const COARSE_SIZE: u32 = 512;

/// What values an option takes: [`Config::validate`] checks them, and the CLI's help, the
/// TypeScript `Options` and docs/options.md state them.
#[derive(Clone, Copy, Debug)]
pub enum Values {
    /// Integers in `min..=max`.
    Integers(u64, u64),
    /// One of these integers.
    OneOf(&'static [u64]),
    /// Numbers from `min` (above it, when `above`), up to `max` if there is one.
    Numbers {
        min: f64,
        above: bool,
        max: Option<f64>,
    },
    /// One of these names.
    Names(&'static [&'static str]),
    Boolean,
    /// A list of [`View`]s, each checked by [`View::check`].
    Views,
}

impl Values {
    /// The rule as a person reads it: "in 1..=64", "4, 8 or 16", "in (0, 1]", "a number > 0".
    pub fn rule(&self) -> String {
        let or = |items: Vec<String>| match items.split_last() {
            Some((last, [])) => last.clone(),
            Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
            None => String::new(),
        };
        match *self {
            Values::Integers(min, max) => format!("in {min}..={max}"),
            Values::OneOf(values) => or(values.iter().map(u64::to_string).collect()),
            Values::Numbers { min, above, max: None } => format!("a number {} {min}", if above { ">" } else { ">=" }),
            Values::Numbers { min, above, max: Some(max) } => {
                format!("in {}{min}, {max}]", if above { "(" } else { "[" })
            }
            Values::Names(names) => or(names.iter().map(|n| format!("`{n}`")).collect()),
            Values::Boolean => "true or false".into(),
            Values::Views => "a list of views".into(),
        }
    }

    fn admits(&self, value: &Value) -> bool {
        match *self {
            Values::Integers(min, max) => value.as_u64().is_some_and(|v| (min..=max).contains(&v)),
            Values::OneOf(values) => value.as_u64().is_some_and(|v| values.contains(&v)),
            Values::Numbers { min, above, max } => value.as_f64().is_some_and(|v| {
                v.is_finite() && (if above { v > min } else { v >= min }) && max.is_none_or(|max| v <= max)
            }),
            Values::Names(names) => value.as_str().is_some_and(|v| names.contains(&v)),
            Values::Boolean => value.is_boolean(),
            Values::Views => value.is_array(),
        }
    }

    fn typescript(&self) -> String {
        match *self {
            Values::OneOf(values) => values.iter().map(u64::to_string).collect::<Vec<_>>().join(" | "),
            Values::Integers(..) | Values::Numbers { .. } => "number".into(),
            Values::Names(names) => names.iter().map(|n| format!("\"{n}\"")).collect::<Vec<_>>().join(" | "),
            Values::Boolean => "boolean".into(),
            Values::Views => "View[]".into(),
        }
    }
}

/// One option: its JavaScript name (the CLI's flag is its kebab case), the values it takes,
/// whether `null` is one of them, and what it does.
pub struct OptionSpec {
    pub name: &'static str,
    pub values: Values,
    pub nullable: bool,
    help: &'static str,
}

impl OptionSpec {
    const fn new(name: &'static str, values: Values, help: &'static str) -> Self {
        OptionSpec { name, values, nullable: false, help }
    }

    const fn or_null(self) -> Self {
        OptionSpec { nullable: true, ..self }
    }

    /// What it does, with the library's constants written in.
    pub fn help(&self) -> String {
        self.help
            .replace("{CONFIDENT_INLIERS}", &CONFIDENT_INLIERS.to_string())
            .replace("{COARSE_SIZE}", &COARSE_SIZE.to_string())
    }

    /// Its default, as the docs write it.
    pub fn default_text(&self) -> String {
        // Serialised once: the CLI writes every option's help at start-up.
        static DEFAULTS: std::sync::OnceLock<Value> = std::sync::OnceLock::new();
        let json = DEFAULTS.get_or_init(|| serde_json::to_value(Config::default()).expect("plain config"));
        match &json[self.name] {
            // f32 fields would show their f64 widening (0.10000000149011612).
            Value::Number(n) if n.as_u64().is_none() => format!("{}", n.as_f64().unwrap_or(0.0) as f32),
            Value::String(s) => s.clone(),
            v => v.to_string(),
        }
    }

    /// The CLI's help line.
    pub fn cli_help(&self) -> String {
        format!("{}: {} (default {})", self.help(), self.rule(), self.default_text())
    }

    fn rule(&self) -> String {
        let rule = self.values.rule();
        if self.nullable { format!("{rule}, or null") } else { rule }
    }
}

/// Every option, in the order the docs list them: the one table that validation, the CLI's
/// flags and help, the TypeScript `Options` (src/web/types.d.ts) and docs/options.md come from
/// (the last two written by `UR2KID_UPDATE_GENERATED=1 cargo test --release --lib`, and checked
/// by that test otherwise).
#[rustfmt::skip]
pub const OPTIONS: &[OptionSpec] = &[
    OptionSpec::new("maxPixels", Values::Integers(1024, 1 << 28), "decoded pixels accepted (width x height); a larger photo is refused from its header, before decoding"),
    OptionSpec::new("maxSize", Values::Integers(32, 8192), "longer side of the network input (larger photos are downscaled; memory grows with its square)"),
    OptionSpec::new("maxKeypoints", Values::Integers(1, 65536), "keypoints kept per photo"),
    OptionSpec::new("localStride", Values::OneOf(&[4, 8, 16]), "grid of the local features: 16 (undilated), 8 (stage 5 dilated as in the paper, 1.4x slower) or 4 (stages 3-5 dilated)"),
    OptionSpec::new("detection", Values::Names(&["gc-dad", "dad"]), "`gc-dad` (per-group L2 responses) or `dad` (D2-Net's channel max)"),
    OptionSpec::new("groups", Values::Integers(1, 64), "GC-DAD channel groups"),
    OptionSpec::new("responseThreshold", Values::Numbers { min: 0.0, above: false, max: None }, "minimum detection response, relative to the map's mean"),
    OptionSpec::new("edgeRatio", Values::Numbers { min: 1.0, above: true, max: None }, "Hessian edge ratio r of the detector"),
    OptionSpec::new("detectOn", Values::Names(&["teacher", "student"]), "the map keypoints are detected on"),
    OptionSpec::new("descriptor", Values::Names(&["teacher", "student"]), "local descriptor: `teacher` (the backbone's stages, 152-d) or `student` (trained, 128-d)"),
    OptionSpec::new("b2Weight", Values::Numbers { min: 0.0, above: false, max: Some(1.0) }, "weight of block B2 (stage 3) against B3 (stage 5) in the local descriptor (teacher or student); 0.5: the paper's concatenation"),
    OptionSpec::new("global", Values::Names(&["gem", "fpn"]), "global descriptor: `fpn` (trained) or `gem` (the backbone's stages as they are)"),
    OptionSpec::new("ratio", Values::Numbers { min: 0.0, above: true, max: Some(1.0) }, "Lowe's ratio test on top of mutual nearest neighbours; null: none").or_null(),
    OptionSpec::new("refine", Values::Boolean, "match-time refinement of the matched points on the dense maps"),
    OptionSpec::new("guided", Values::Boolean, "second refinement with patches warped by the local affine maps of the inliers"),
    OptionSpec::new("refineRadius", Values::Integers(0, 4), "refinement search radius in cells"),
    OptionSpec::new("refineStep", Values::Numbers { min: 0.05, above: false, max: Some(1.0) }, "refinement candidate spacing in cells"),
    OptionSpec::new("refineTemperature", Values::Numbers { min: 0.0, above: true, max: None }, "soft-argmax temperature at the fine levels"),
    OptionSpec::new("refineLevels", Values::Integers(0, 3), "refinement levels, coarse first"),
    OptionSpec::new("model", Values::Names(&["fundamental", "homography"]), "geometry verified by RANSAC: `fundamental`, or `homography` for flat scenes"),
    OptionSpec::new("threshold", Values::Numbers { min: 0.0, above: true, max: Some(100.0) }, "RANSAC inlier threshold in pixels"),
    OptionSpec::new("ransacIterations", Values::Integers(1, 100_000), "RANSAC's most iterations (it stops sooner once confident); fewer is faster on pairs that fail"),
    OptionSpec::new("densify", Values::Boolean, "after a match judged the same place, each keypoint still unmatched looks for its match where the verified model puts it (the verdict is made before)"),
    OptionSpec::new("views", Values::Names(&["fast", "auto", "thorough"]), "synthesised views of the second photo, which must be an image (rotations, zoom, tilts): `fast` (none), `auto` (while the match has fewer than {CONFIDENT_INLIERS} inliers, or when it finds B turned or zoomed) or `thorough` (all)"),
    OptionSpec::new("viewsBudget", Values::Numbers { min: 0.0, above: false, max: None }, "seconds the views of one match may take; 0: no limit"),
    OptionSpec::new("viewsSchedule", Values::Views, "the views to try, in order, as JSON ([{\"kind\": \"rotate\", \"degrees\": 90}, {\"kind\": \"zoom\", \"factor\": 2, \"degrees\": 45}, {\"kind\": \"tilt\", \"t\": 4, \"degrees\": 45}]); null: the default schedule").or_null(),
    OptionSpec::new("viewsCoarse", Values::Boolean, "`thorough` screens its views with both photos at {COARSE_SIZE} px first, then tries the best at full size (about a third of the time); false: every view at full size"),
];

/// The option named `name` (camel case).
pub fn option(name: &str) -> Option<&'static OptionSpec> {
    OPTIONS.iter().find(|o| o.name == name)
}

/// The TypeScript `Options` interface, one doc comment an option.
pub fn options_typescript() -> String {
    let mut out = String::from(
        "/** The options of `ur2kid::Config` (docs/options.md); each is checked as the CLI checks it. Generated from `config::OPTIONS`. */\nexport interface Options {\n",
    );
    for o in OPTIONS {
        let ts = o.values.typescript();
        let ts = if o.nullable { format!("{ts} | null") } else { ts };
        out += &format!("  /** {}: {} (default {}). */\n  {}?: {ts};\n", o.help(), o.rule(), o.default_text(), o.name);
    }
    out + "}\n"
}

/// The table of docs/options.md.
pub fn options_markdown() -> String {
    let mut out = String::from("| option | CLI flag | default | values | what |\n|---|---|---|---|---|\n");
    for o in OPTIONS {
        out += &format!(
            "| `{}` | `--{}` | {} | {} | {} |\n",
            o.name,
            kebab_case(o.name),
            o.default_text(),
            o.rule(),
            o.help()
        );
    }
    out
}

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
        if option(&key).is_none() {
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
            match name.filter(|n| option(n).is_some()) {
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
        let json = serde_json::to_value(self).map_err(|e| Error::InvalidOption(e.to_string()))?;
        for o in OPTIONS {
            let value = &json[o.name];
            let admitted = o.values.admits(value) || (o.nullable && value.is_null());
            if !admitted {
                return Err(Error::InvalidOption(format!(
                    "`{}` is {value}; it must be {}",
                    kebab_case(o.name),
                    o.values.rule()
                )));
            }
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
        let mut names: Vec<_> = OPTIONS.iter().map(|o| o.name.to_string()).collect();
        fields.sort();
        names.sort();
        assert_eq!(fields, names);
        Config::default().validate().unwrap();
    }

    #[test]
    fn the_typescript_options_and_the_options_page_are_made_from_the_table() {
        let types = options_typescript();
        crate::generated::check(
            "src/web/types.d.ts",
            "/** The options of `ur2kid::Config`",
            "/** A synthesised view",
            &types,
        );
        crate::generated::check("docs/options.md", "| option | CLI flag |", "\nThe table is made", &options_markdown());
        for o in OPTIONS {
            assert!(types.contains(&format!("  {}?: ", o.name)), "{}", o.name);
        }
        // The help states the library's own constants.
        assert!(option("views").unwrap().help().contains(&format!("fewer than {CONFIDENT_INLIERS} inliers")));
        assert!(option("viewsCoarse").unwrap().help().contains(&format!("at {COARSE_SIZE} px")));
    }

    #[test]
    fn the_table_states_each_rule_validate_enforces() {
        let rules: Vec<String> = OPTIONS.iter().map(|o| o.values.rule()).collect();
        assert_eq!(option("localStride").unwrap().values.rule(), "4, 8 or 16");
        assert_eq!(option("ratio").unwrap().rule(), "in (0, 1], or null");
        assert_eq!(option("b2Weight").unwrap().values.rule(), "in [0, 1]");
        assert_eq!(option("edgeRatio").unwrap().values.rule(), "a number > 1");
        assert_eq!(option("model").unwrap().values.rule(), "`fundamental` or `homography`");
        assert_eq!(option("b2Weight").unwrap().default_text(), "0.1");
        assert!(rules.iter().all(|r| !r.is_empty()));
        let e = Config::default().set("edgeRatio", parse_value("1")).unwrap_err().to_string();
        assert!(e.contains("`edge-ratio` is 1.0; it must be a number > 1"), "{e}");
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
