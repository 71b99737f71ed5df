//! The match of a pair as the front ends hand it out: the CLI's JSON ([`MatchFile`]) and the
//! JavaScript object (`web::convert::match_to_js`), described field by field in one table,
//! [`MATCH_FIELDS`], from which the TypeScript `MatchResult` is written and against which the
//! tests check both shapes.

use serde::Serialize;

use crate::config::View;
use crate::types::{Features, MatchResult};
use crate::views::ViewMatch;

/// `ur2kid match --json`: the result's own fields and the keypoints its matches index.
#[derive(Serialize)]
pub struct MatchFile<'a> {
    pub keypoints0: &'a [[f32; 2]],
    pub keypoints1: &'a [[f32; 2]],
    #[serde(flatten)]
    pub result: &'a MatchResult,
    pub extract_ms: [f64; 2],
    pub view: Option<View>,
    pub aligned: bool,
    pub views_tried: usize,
    pub views_ms: f64,
}

impl<'a> MatchFile<'a> {
    pub fn new(vm: &'a ViewMatch, [a, b]: [&Features; 2]) -> Self {
        MatchFile {
            keypoints0: &vm.a.keypoints,
            keypoints1: &vm.b.keypoints,
            result: &vm.result,
            extract_ms: [a.timings.total_ms, b.timings.total_ms],
            view: vm.view,
            aligned: vm.aligned,
            views_tried: vm.views_tried,
            views_ms: vm.views_ms,
        }
    }
}

/// One field of a match result: its name in the JavaScript object, the keys of the CLI's JSON
/// that carry it, its TypeScript type and what it means.
pub struct MatchField {
    pub js: &'static str,
    pub json: &'static [&'static str],
    pub ts: &'static str,
    pub doc: &'static str,
}

const fn field(js: &'static str, json: &'static [&'static str], ts: &'static str, doc: &'static str) -> MatchField {
    MatchField { js, json, ts, doc }
}

/// Every field of a match result, in the JavaScript object's order.
#[rustfmt::skip]
pub const MATCH_FIELDS: &[MatchField] = &[
    field("width0", &[], "number", "The first photo's size in pixels."),
    field("height0", &[], "number", ""),
    field("width1", &[], "number", "The second photo's size in pixels."),
    field("height1", &[], "number", ""),
    field("keypoints0", &["keypoints0"], "Float32Array", "x,y per keypoint of the first photo (the JSON: [x, y] pairs), in its own pixels."),
    field("keypoints1", &["keypoints1"], "Float32Array", "x,y per keypoint of the second photo, in its own pixels (the winning view's keypoints, mapped back, where the view was made of it)."),
    field("matches", &["matches"], "Uint32Array", "i0,j0,i1,j1,...: indices into keypoints0 and keypoints1 (the JSON: [i, j] pairs)."),
    field("points1", &["points1"], "Float32Array", "x,y per match: where it lands in the second photo after refinement; the model is fitted to these."),
    field("similarity", &["similarity"], "Float32Array", "Descriptor similarity per match."),
    field("inliers", &["inliers"], "Uint8Array", "1 for the matches the model accepts (the JSON: booleans)."),
    field("numInliers", &["num_inliers"], "number", ""),
    field("mutualInliers", &["mutual_inliers"], "number", "Inliers among the mutual nearest neighbours alone: the verdict's evidence. `numInliers` also counts the matches that `densify` found where the model puts them."),
    field("model", &["model_kind", "model"], "{ kind: \"fundamental\" | \"homography\"; matrix: Float64Array } | null", "Row-major 3x3 homography (first -> second) or fundamental matrix (x1ᵀ F x0 = 0); null when RANSAC found none (the JSON: `model_kind` and `model`, the 9 numbers or null)."),
    field("retrievalScore", &["retrieval_score"], "number", "Cosine similarity of the global descriptors."),
    field("samePlace", &["same_place"], "boolean", "Same place or not, from the retrieval score and the inliers together (calibrated with the heads)."),
    field("timings", &["extract_ms", "match_ms", "verify_ms", "views_ms"], "{ extract0: ExtractTimings | null; extract1: ExtractTimings | null; matchMs: number; verifyMs: number; viewsMs: number }", "Milliseconds; a photo's extraction is null when it came as features (the JSON: `extract_ms`, the two totals)."),
    field("view", &["view"], "View | null", "The view of the second photo that won (`null`: the photo as it is); keypoints1, points1 and the model are in its own pixels either way."),
    field("aligned", &["aligned"], "boolean", "Whether one photo was then warped onto the other by that view's match, and the match made again."),
    field("viewsTried", &["views_tried"], "number", ""),
];

/// The TypeScript interface of a match result, from [`MATCH_FIELDS`].
pub fn match_result_typescript() -> String {
    let mut ts = String::from("/** The match of a pair (`Matcher.match`). */\nexport interface MatchResult {\n");
    for f in MATCH_FIELDS {
        if !f.doc.is_empty() {
            ts.push_str(&format!("  /** {} */\n", f.doc));
        }
        ts.push_str(&format!("  {}: {};\n", f.js, f.ts));
    }
    ts.push_str("}\n");
    ts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_typescript_match_result_is_made_from_the_table() {
        crate::generated::check(
            "src/web/types.d.ts",
            "/** The match of a pair",
            "export interface IndexOptions",
            &match_result_typescript(),
        );
    }

    #[test]
    fn the_json_keys_of_the_table_are_those_serde_writes() {
        let result = MatchResult {
            matches: vec![],
            points1: vec![],
            similarity: vec![],
            inliers: vec![],
            num_inliers: 0,
            mutual_inliers: 0,
            model_kind: crate::geometry::GeometryModel::Fundamental,
            model: None,
            retrieval_score: 0.0,
            same_place: false,
            match_ms: 0.0,
            verify_ms: 0.0,
        };
        let vm = ViewMatch::as_is(result, Default::default(), Default::default());
        let f = Features::default();
        let json = serde_json::to_value(MatchFile::new(&vm, [&f, &f])).unwrap();
        let mut written: Vec<&str> = json.as_object().unwrap().keys().map(String::as_str).collect();
        let mut listed: Vec<&str> = MATCH_FIELDS.iter().flat_map(|f| f.json.iter().copied()).collect();
        written.sort();
        listed.sort();
        assert_eq!(written, listed);
    }
}
