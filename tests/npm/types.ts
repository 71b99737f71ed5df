// An app's use of the package, type-checked against the declarations in pkg/ (scripts/test-web
// runs `tsc -p tests/npm`): a wrong name or type in the .d.ts, or one that no longer matches
// the API used here, fails the suite.
import init, { Index, Matcher, confidentInliers, probeImage } from "../../pkg/ur2kid.js";
import type { ErrorCode, Features, MatchResult, Options, SearchHit, Ur2kidError } from "../../pkg/ur2kid.js";

export async function use(weights: Uint8Array, a: Blob, b: Blob): Promise<string[]> {
  await init();
  const options: Options = { maxSize: 640, views: "auto", viewsSchedule: [{ kind: "rotate", degrees: 90 }] };
  const matcher = await Matcher.create({ weights, backend: "cpu", ...options });
  const fa: Features = await matcher.extract(a);
  const r: MatchResult = await matcher.match(fa, b, { onView: (p) => console.log(p.index, p.planned) });
  const weak = r.mutualInliers < confidentInliers() || !r.samePlace;
  const { width, height } = probeImage(new Uint8Array(await a.arrayBuffer()));
  const plain: MatchResult = await matcher.match(a, b);   // options are optional
  const index = matcher.createIndex({ descriptorBits: 4 });
  const again = await matcher.createIndex().search(a);
  await index.add("a", fa);
  const copy: Index = Index.fromBytes(index.toBytes(), matcher);
  const hits: SearchHit[] = await copy.search(b, { top: 5, rerank: 5 });
  const site: Index = await Index.open("https://example.org/photos.ur2kid", matcher);
  const fetched: number = site.bytesFetched;
  try {
    await matcher.extract(new Uint8Array(3));
  } catch (e) {
    const code: ErrorCode = (e as Ur2kidError).code;
    if (code === "unsupported-image") console.log("refused");
  }
  return [String(weak), String(width * height), String(plain.numInliers + again.length + fetched), ...hits.map((h) => `${h.id} ${h.score} ${h.inliers ?? "-"}`)];
}
