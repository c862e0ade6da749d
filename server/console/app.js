// The operators' console: a hash router over the pages below. Each view keeps its filters in the
// URL (#/library/NAME/activity?kind=imported&actor=...), so a view can be bookmarked and shared.

import { ApiError, all, call, get, lib, session } from "./api.js";
import { banner, download, h, mount, num, ramp, s, table, typed, when } from "./ui.js";

const main = () => document.getElementById("main");
let me = null; // {id, role, libraries} of the signed-in key
const isAdmin = () => me && me.role === "admin";

// ---- routing -----------------------------------------------------------------------------

function parse() {
  const [path, query] = (location.hash.slice(1) || "/libraries").split("?");
  return { parts: path.split("/").filter(Boolean).map(decodeURIComponent), params: new URLSearchParams(query || "") };
}

export function link(path, params = {}) {
  const query = new URLSearchParams();
  for (const [k, v] of Object.entries(params)) {
    for (const one of Array.isArray(v) ? v : [v]) if (one !== undefined && one !== null && one !== "") query.append(k, one);
  }
  const text = query.toString();
  return "#" + path + (text ? "?" + text : "");
}

const go = (path, params) => { location.hash = link(path, params); };

// One render at a time: a hash change during a render runs one more render when it ends, so a
// slow page never paints over a newer one.
let rendering = null;
let again = false;

function render() {
  if (rendering) {
    again = true;
    return rendering;
  }
  rendering = draw().finally(() => {
    rendering = null;
    if (again) {
      again = false;
      render();
    } else {
      document.body.dataset.view = location.hash || "#";
    }
  });
  return rendering;
}

async function draw() {
  banner(null);
  const { parts, params } = parse();
  const started = performance.now();
  if (!session.key()) {
    header(null);
    return signIn();
  }
  if (!me) {
    try {
      me = await get("/v1/keys/me");
    } catch (error) {
      session.clear();
      me = null;
      header(null);
      return signIn(error instanceof ApiError && error.status === 401 ? "That key is not known to this server." : String(error.message));
    }
  }
  header(parts[0]);
  try {
    if (parts[0] === "library" && parts[1]) await libraryPage(parts[1], parts[2] || "overview", params);
    else if (parts[0] === "keys") await keysPage();
    else await librariesPage(params);
  } catch (error) {
    if (error instanceof ApiError && error.status === 401) {
      session.clear();
      me = null;
      again = true;
      return;
    }
    banner(error.message || String(error));
  }
  document.body.dataset.rendered = String(Math.round(performance.now() - started));
}

function header(here) {
  mount(document.getElementById("nav"),
    me ? [h("a", { href: "#/libraries", class: here === "libraries" || here === "library" ? "here" : null }, "Libraries"),
      isAdmin() ? h("a", { href: "#/keys", class: here === "keys" ? "here" : null }, "Keys") : null] : []);
  const who = document.getElementById("whoami");
  if (!me) return mount(who);
  const scope = me.libraries ? me.libraries.join(", ") : "all libraries";
  mount(who, h("span", { id: "signed-in" }, `key ${me.id} · ${me.role} · ${scope}`),
    h("button", { class: "plain", id: "sign-out", onclick: () => { session.clear(); me = null; go("/libraries"); render(); } }, "Sign out"));
}

function signIn(message) {
  const input = h("input", { type: "password", id: "key", autocomplete: "off", size: 48, placeholder: "ab_… or the admin key" });
  const submit = (event) => {
    event.preventDefault();
    if (!input.value.trim()) return;
    session.set(input.value.trim());
    me = null;
    delete document.body.dataset.view;
    render();
  };
  mount(main(), h("h1", {}, "Sign in"),
    h("form", { class: "card", id: "signin", onsubmit: submit },
      h("p", { class: "muted" }, "Paste an API key. It stays in this tab (sessionStorage) and is sent as a Bearer header; an agent key sees read-only pages."),
      h("div", { class: "row" }, h("label", { for: "key" }, "API key"), input, h("button", { type: "submit" }, "Sign in"))));
  if (message) banner(message);
  input.focus();
}

// ---- libraries ---------------------------------------------------------------------------

async function librariesPage(params) {
  const items = await all("/v1/libraries");
  const q = params.get("q") || "";
  const shown = items.filter((l) => l.name.toLowerCase().includes(q.toLowerCase()));
  const search = h("input", { type: "text", id: "search", value: q, placeholder: "search by name",
    onchange: (e) => go("/libraries", { q: typed(e.target) }) });
  mount(main(), h("h1", {}, "Libraries"),
    h("div", { class: "row" }, search, h("span", { class: "muted" }, `${shown.length} of ${items.length}`)),
    table([
      { label: "name", value: (l) => h("a", { href: link(`/library/${encodeURIComponent(l.name)}`) }, l.name) },
      { label: "size", num: true, value: (l) => `${l.size} / ${l.k_max}` },
      { label: "version", num: true, value: (l) => l.version },
      { label: "submissions", num: true, value: (l) => l.submissions },
      { label: "feature space", value: (l) => l.feature_space },
      { label: "updated", value: (l) => when(l.updated_at) },
    ], shown, { id: "libraries" }));
}

const TABS = [
  ["overview", "Overview"], ["assets", "Assets"], ["map", "Asset map"], ["bridge", "Bridge explorer"],
  ["activity", "Activity"], ["transfer", "Export · import · merge", true], ["snapshots", "Snapshots", true],
];

async function libraryPage(name, tab, params) {
  const info = await get(lib(name));
  const base = `/library/${encodeURIComponent(name)}`;
  const tabs = h("div", { class: "tabs" }, TABS.filter(([, , admin]) => !admin || isAdmin()).map(([id, label]) =>
    h("a", { href: link(id === "overview" ? base : `${base}/${id}`), class: id === tab ? "here" : null, id: `tab-${id}` }, label)));
  const body = h("div", { id: "page" });
  mount(main(), h("h1", {}, info.name), tabs, body);
  const pages = { overview, assets: assetsTab, map: mapTab, bridge: bridgeTab, activity: activityTab, transfer: transferTab, snapshots: snapshotsTab };
  await (pages[tab] || overview)(body, info, params, base);
}

function needsAdmin(body) {
  mount(body, h("p", { class: "muted", id: "needs-admin" }, "This view needs an admin key."));
}

async function overview(body, info) {
  const stat = (label, value, id) => h("div", { class: "stat" }, h("span", { class: "muted" }, label), h("b", { id }, value));
  const health = info.size >= info.k_max ? "at its budget: new assets merge" : `${info.k_max - info.size} free slots`;
  const parts = [
    h("div", { class: "grid" },
      stat("assets", `${info.size} / ${info.k_max}`, "size"), stat("version", info.version, "version"),
      stat("submissions", info.submissions, "submissions"), stat("budget", health, "budget"),
      stat("updated", when(info.updated_at), "updated"), stat("created", when(info.created_at), "created")),
    h("div", { class: "card" },
      h("p", {}, `feature space ${info.feature_space} · C = ${info.dim} · L = ${info.prompt_len} · merge rule ${info.merge_rule}`),
      h("p", { class: "muted" }, "admission: " + (Object.entries(info.admission || {}).filter(([, v]) => v !== null).map(([k, v]) => `${k} ${v}`).join(", ") || "no checks"))),
  ];
  parts.push(isAdmin() ? settingsForm(info) : h("p", { class: "muted" }, "Settings can be changed with an admin key."));
  mount(body, parts);
}

function settingsForm(info) {
  const field = (id, label, value, step) => [h("label", { for: id }, label),
    h("input", { type: "number", id, value, step, min: id === "set-k_max" ? 1 : 0 })];
  const confirmBox = h("div", { id: "confirm-box" });
  const form = h("form", { class: "card", id: "settings" }, h("h2", {}, "Settings"),
    h("div", { class: "row" }, field("set-k_max", "k_max", info.k_max, 1), field("set-lam", "lambda", info.lam, "any"), field("set-tau", "tau", info.tau, "any"),
      h("button", { type: "submit", id: "save-settings" }, "Save")), confirmBox);
  const save = async (changes) => {
    const updated = await call("PATCH", lib(info.name), { json: changes });
    banner(`Saved: k_max ${updated.k_max}, lambda ${updated.lam}, tau ${updated.tau}; ${updated.size} assets, version ${updated.version}.`, true);
    await overview(document.getElementById("page"), updated);
  };
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const changes = {};
    const k = Number(form.querySelector("#set-k_max").value);
    const lam = Number(form.querySelector("#set-lam").value);
    const tau = Number(form.querySelector("#set-tau").value);
    if (k !== info.k_max) changes.k_max = k;
    if (lam !== info.lam) changes.lam = lam;
    if (tau !== info.tau) changes.tau = tau;
    if (!Object.keys(changes).length) return banner("Nothing changed.", true);
    const merges = changes.k_max !== undefined ? Math.max(0, info.size - changes.k_max) : 0;
    if (!merges) return save(changes).catch((e) => banner(e.message));
    mount(confirmBox, h("div", { class: "confirm", id: "confirm-k_max" },
      `Lowering k_max from ${info.k_max} to ${changes.k_max} merges ${merges} pair${merges === 1 ? "" : "s"} of nearest assets now (a snapshot is kept first). `,
      h("button", { class: "danger", type: "button", id: "confirm-yes", onclick: () => save(changes).catch((e) => banner(e.message)) }, `Merge ${merges} and save`),
      " ", h("button", { class: "plain", type: "button", onclick: () => mount(confirmBox) }, "Cancel")));
  });
  return form;
}

// ---- assets ------------------------------------------------------------------------------

const PAGE = 50;

async function assetsTab(body, info, params, base) {
  const assets = await all(`${lib(info.name)}/assets`, {}, 5000);
  const sort = params.get("sort") || "updated_at";
  const dir = params.get("dir") || "desc";
  const agent = params.get("agent") || "";
  const page = Math.max(1, Number(params.get("page") || 1));
  const shown = assets.filter((a) => !agent || String(a.agent_id || "").toLowerCase().includes(agent.toLowerCase()));
  const key = (a) => a[sort] ?? "";
  shown.sort((a, b) => (key(a) < key(b) ? -1 : key(a) > key(b) ? 1 : 0) * (dir === "asc" ? 1 : -1));
  const pages = Math.max(1, Math.ceil(shown.length / PAGE));
  const at = Math.min(page, pages);
  const state = { sort, dir, agent, page: at };
  const to = (changes) => go(`${base}/assets`, { ...state, ...changes });
  const onsort = (column) => to({ sort: column, dir: column === sort && dir === "desc" ? "asc" : "desc", page: 1 });
  mount(body,
    h("div", { class: "row" }, h("label", { for: "agent-filter" }, "agent"),
      h("input", { type: "text", id: "agent-filter", value: agent, placeholder: "filter by agent id", onchange: (e) => to({ agent: typed(e.target), page: 1 }) }),
      h("span", { class: "muted" }, `${shown.length} of ${assets.length} assets`)),
    table([
      { label: "id", sort: "id", value: (a) => h("a", { href: link(`${base}/map`, { asset: a.id }) }, a.id.slice(0, 12)) },
      { label: "count", sort: "count", num: true, value: (a) => a.count },
      { label: "uncertainty", sort: "uncertainty", num: true, value: (a) => num(a.uncertainty) },
      { label: "agent", sort: "agent_id", value: (a) => h("span", { class: "agent wrap" }, a.agent_id ?? "") },
      { label: "created", sort: "created_at", value: (a) => when(a.created_at) },
      { label: "updated", sort: "updated_at", value: (a) => when(a.updated_at) },
    ], shown.slice((at - 1) * PAGE, at * PAGE), { id: "assets", sortBy: { key: sort, dir }, onsort }),
    h("div", { class: "row pager" },
      h("button", { class: "plain", id: "prev", disabled: at <= 1, onclick: () => to({ page: at - 1 }) }, "‹ previous"),
      h("span", { id: "page-of" }, `page ${at} of ${pages}`),
      h("button", { class: "plain", id: "next", disabled: at >= pages, onclick: () => to({ page: at + 1 }) }, "next ›")));
}

// ---- asset map ---------------------------------------------------------------------------

async function mapTab(body, info, params, base) {
  const map = await get(`${lib(info.name)}/map`);
  const detail = h("div", { id: "asset-detail", class: "card" }, h("p", { class: "muted" }, "Click an asset for its neighbours and provenance."));
  const W = 640, H = 460, pad = 30;
  const xs = [...map.x, ...(map.source ? [map.source.x] : [])];
  const ys = [...map.y, ...(map.source ? [map.source.y] : [])];
  const span = (v) => { const lo = Math.min(...v, 0), hi = Math.max(...v, 0); return [lo, hi - lo || 1]; };
  const [x0, dx] = span(xs), [y0, dy] = span(ys);
  const px = (x) => pad + ((x - x0) / dx) * (W - 2 * pad);
  const py = (y) => H - pad - ((y - y0) / dy) * (H - 2 * pad);
  const umax = Math.max(...map.uncertainty, 1e-9), umin = Math.min(...map.uncertainty, umax);
  const cmax = Math.max(...map.counts, 1);
  const dots = map.ids.map((id, i) => s("circle", {
    class: "dot", id: `dot-${id}`, cx: px(map.x[i]).toFixed(1), cy: py(map.y[i]).toFixed(1),
    r: (3 + 9 * Math.sqrt(map.counts[i] / cmax)).toFixed(1),
    fill: ramp((map.uncertainty[i] - umin) / (umax - umin || 1)),
    onclick: () => go(`${base}/map`, { asset: id }),
  }, s("title", {}, `${id} · count ${map.counts[i]} · u ${num(map.uncertainty[i])} · ${map.agent_ids[i] ?? ""}`)));
  const source = map.source ? s("g", { id: "source-mark" },
    s("path", { class: "source", d: `M${px(map.source.x) - 7},${py(map.source.y)} h14 M${px(map.source.x)},${py(map.source.y) - 7} v14` }),
    s("text", { x: px(map.source.x) + 9, y: py(map.source.y) - 6 }, "source")) : null;
  const pct = (v) => `${(100 * v).toFixed(0)}%`;
  const svg = s("svg", { id: "map", width: W, height: H, viewBox: `0 0 ${W} ${H}` },
    s("text", { x: pad, y: H - 8 }, `axis 1 (${pct(map.explained[0] || 0)} of the variance)`),
    s("text", { x: 6, y: 16 }, `axis 2 (${pct(map.explained[1] || 0)})`), dots, source);
  mount(body, h("p", { class: "muted" }, `${map.ids.length} assets, version ${map.version}: classical MDS on W2 (PCA of the [mean; std] rows). Size: count; colour: uncertainty (dark low, yellow high); red cross: the source statistics.`),
    h("div", { class: "split" }, svg, detail));
  const picked = params.get("asset");
  if (picked) await showDetail(detail, info, picked, base);
}

async function showDetail(panel, info, id, base) {
  document.querySelectorAll("svg .dot.picked").forEach((d) => d.classList.remove("picked"));
  const dot = document.getElementById(`dot-${id}`);
  if (dot) dot.classList.add("picked");
  const d = await get(`${lib(info.name)}/assets/${encodeURIComponent(id)}/detail`, { neighbours: 5 });
  const a = d.asset;
  mount(panel, h("h2", {}, "Asset ", h("code", { id: "detail-id" }, a.id)),
    h("p", {}, `count ${a.count} · uncertainty ${num(a.uncertainty)} · agent `, h("span", { class: "agent wrap", id: "detail-agent" }, a.agent_id ?? "none")),
    h("p", { class: "muted" }, `added ${when(a.created_at)} · updated ${when(a.updated_at)}`),
    h("p", { id: "provenance" }, isAdmin()
      ? `added by key ${d.contributor ?? "unknown"}${d.mixed ? "; mixes submissions of other keys" : "; holds only that key's submissions"}`
      : "the contributing key is shown to admin keys"),
    d.source_w2 !== null ? h("p", {}, `W2 from the source statistics: ${num(d.source_w2)}`) : null,
    h("h2", {}, "Nearest assets (W2)"),
    table([
      { label: "id", value: (n) => h("a", { href: link(`${base}/map`, { asset: n.id }) }, n.id.slice(0, 12)) },
      { label: "W2", num: true, value: (n) => num(n.w2) },
      { label: "count", num: true, value: (n) => n.count },
      { label: "agent", value: (n) => h("span", { class: "agent wrap" }, n.agent_id ?? "") },
    ], d.neighbours, { id: "neighbours" }),
    isAdmin() ? [h("h2", {}, "History"), table([
      { label: "time", value: (e) => when(e.created_at) }, { label: "kind", value: (e) => e.kind },
      { label: "by", value: (e) => e.actor }, { label: "detail", value: (e) => h("code", { class: "wrap" }, detailText(e.detail)) },
    ], d.events, { id: "history" })] : null,
    h("p", {}, h("a", { href: link(`${base}/bridge`, { asset: a.id }) }, "Bridge from this asset's statistics →")));
}

function detailText(detail) {
  return Object.entries(detail || {}).map(([k, v]) => `${k}=${typeof v === "object" ? JSON.stringify(v) : v}`).join(", ");
}

// ---- bridge explorer -----------------------------------------------------------------------

async function bridgeTab(body, info, params, base) {
  const chosen = params.get("asset") || "";
  const picker = h("input", { type: "text", id: "bridge-asset", value: chosen, size: 40, placeholder: "an asset id (or pick one on the map)" });
  const pasted = h("textarea", { id: "bridge-target", placeholder: '{"mean": [...], "std": [...]} (C numbers each)' });
  const out = h("div", { id: "bridge-result" });
  const run = async () => {
    let target;
    try {
      target = JSON.parse(pasted.value);
    } catch (_) {
      return banner("The target is not JSON: {\"mean\": [...], \"std\": [...]}");
    }
    try {
      const [exact, paper] = await Promise.all(["exact", "paper"].map((method) =>
        call("POST", `${lib(info.name)}/bridge`, { json: { mean: target.mean, std: target.std, method, encoding: "list", weights: "support" } })));
      await showBridge(out, info, exact, paper);
    } catch (error) {
      banner(error.message);
    }
  };
  mount(body, h("div", { class: "card" },
    h("form", { class: "row", onsubmit: (e) => { e.preventDefault(); go(`${base}/bridge`, { asset: typed(picker).trim() }); } },
      h("label", { for: "bridge-asset" }, "target: an asset's statistics"), picker, h("button", { type: "submit", class: "plain" }, "Use")),
    pasted, h("div", { class: "row" }, h("button", { id: "bridge-run", onclick: run }, "Bridge (exact and paper)"))), out);
  if (chosen) {
    const a = await get(`${lib(info.name)}/assets/${encodeURIComponent(chosen)}`, { include: "tensors", encoding: "list" });
    pasted.value = JSON.stringify({ mean: a.mean, std: a.std });
    await run();
  }
}

const SHOWN_WEIGHTS = 20;

async function showBridge(out, info, exact, paper) {
  const ids = [...new Set([...Object.keys(exact.weights), ...Object.keys(paper.weights)])];
  ids.sort((a, b) => (exact.weights[b] || 0) - (exact.weights[a] || 0));
  const shown = ids.slice(0, SHOWN_WEIGHTS);
  // the assets either method mixes (the answers list only those); the agents behind the heaviest,
  // one small read each (a library may hold thousands)
  const assets = await Promise.all(shown.map((id) => get(`${lib(info.name)}/assets/${encodeURIComponent(id)}`).catch(() => null)));
  const agentOf = Object.fromEntries(assets.filter(Boolean).map((a) => [a.id, a.agent_id]));
  mount(out, h("div", { class: "card" },
    h("div", { class: "grid" },
      [["exact", exact], ["paper", paper]].map(([label, b]) => h("div", { class: "stat" },
        h("span", { class: "muted" }, `${label}: residual W2 · J`),
        h("b", { id: `${label}-residual` }, `${num(b.residual)} · ${num(b.objective)}`)))),
    table([
      { label: "asset", value: (id) => id.slice(0, 12) },
      { label: "agent", value: (id) => h("span", { class: "agent wrap" }, agentOf[id] ?? "") },
      { label: "exact weight", num: true, value: (id) => num(exact.weights[id] || 0) },
      { label: "paper weight", num: true, value: (id) => num(paper.weights[id] || 0) },
    ], shown, { id: "weights" }),
    ids.length > shown.length ? h("p", { class: "muted" }, `${ids.length - shown.length} more assets with smaller weights.`) : null));
}

// ---- activity ----------------------------------------------------------------------------

const KINDS = ["asset_added", "asset_merged", "asset_refused", "imported", "merged_from", "library_updated", "source_stats_set",
  "asset_deleted", "contributions_removed", "snapshot_taken", "snapshot_deleted", "restored", "library_created"];

async function activityTab(body, info, params, base) {
  if (!isAdmin()) return needsAdmin(body);
  const interval = params.get("interval") || "hour";
  const kinds = params.getAll("kind");
  const actor = params.get("actor") || "";
  const since = params.get("since") || "";
  const chartSince = { minute: 2 * 3600e3, hour: 48 * 3600e3, day: 60 * 86400e3 }[interval] || 48 * 3600e3;
  const [activity, events] = await Promise.all([
    get(`${lib(info.name)}/activity`, { interval, since: new Date(Date.now() - chartSince).toISOString() }),
    get(`${lib(info.name)}/events`, { kind: kinds, actor: actor || undefined, since: since || undefined, limit: 500, order: "newest" }),
  ]);
  const state = { interval, kind: kinds, actor, since };
  const to = (changes) => go(`${base}/activity`, { ...state, ...changes });
  const kindBox = h("select", { id: "kind-filter", multiple: true, size: 4 },
    KINDS.map((k) => h("option", { value: k, selected: kinds.includes(k) ? true : null }, k)));
  mount(body,
    h("div", { class: "row" }, h("label", { for: "interval" }, "buckets"),
      h("select", { id: "interval", onchange: (e) => to({ interval: e.target.value }) },
        ["minute", "hour", "day"].map((v) => h("option", { value: v, selected: v === interval ? true : null }, v))),
      h("span", { class: "legend" }, h("span", { class: "added" }), "added", h("span", { class: "merged" }), "merged",
        h("span", { class: "refused" }), "refused", h("span", { class: "bridges" }), "bridges")),
    activityChart(activity),
    h("h2", {}, "Audit trail (newest first)"),
    h("form", { class: "row", id: "event-filters", onsubmit: (e) => {
      e.preventDefault();
      to({ kind: [...kindBox.selectedOptions].map((o) => o.value), actor: typed(e.target.querySelector("#actor-filter")),
        since: typed(e.target.querySelector("#since-filter")) });
    } }, h("label", { for: "kind-filter" }, "kind"), kindBox,
      h("label", { for: "actor-filter" }, "actor"), h("input", { type: "text", id: "actor-filter", value: actor, placeholder: "key id" }),
      h("label", { for: "since-filter" }, "since"), h("input", { type: "text", id: "since-filter", value: since, placeholder: "2026-12-16T09:00Z" }),
      h("button", { type: "submit", id: "apply-filters" }, "Apply")),
    table([
      { label: "id", num: true, value: (e) => e.id }, { label: "time", value: (e) => when(e.created_at) },
      { label: "kind", value: (e) => e.kind }, { label: "actor", value: (e) => e.actor },
      { label: "detail", value: (e) => h("code", { class: "wrap" }, detailText(e.detail)) },
    ], events.items, { id: "events" }),
    events.next_cursor ? h("p", { class: "muted" }, "The newest 500 matching events; narrow the filters to see older ones.") : null);
}

function activityChart(activity) {
  const W = 900, H = 220, pad = 34;
  const b = activity.buckets;
  const n = Math.max(b.length, 1);
  const top = Math.max(1, ...b.map((x) => x.added + x.merged + x.refused));
  const btop = Math.max(1, ...b.map((x) => x.bridges));
  const bw = (W - 2 * pad) / n;
  const y = (v, t) => H - pad - (v / t) * (H - 2 * pad);
  const bars = b.map((x, i) => {
    let base = 0;
    return ["added", "merged", "refused"].map((k) => {
      const r = s("rect", { class: `bar-${k}`, x: (pad + i * bw).toFixed(1), width: Math.max(bw - 1, 1).toFixed(1),
        y: y(base + x[k], top).toFixed(1), height: (y(base, top) - y(base + x[k], top)).toFixed(1) },
        s("title", {}, `${when(x.start)}: ${x.added} added, ${x.merged} merged, ${x.refused} refused, ${x.bridges} bridges`));
      base += x[k];
      return r;
    });
  });
  const line = b.map((x, i) => `${i ? "L" : "M"}${(pad + (i + 0.5) * bw).toFixed(1)},${y(x.bridges, btop).toFixed(1)}`).join(" ");
  return s("svg", { id: "activity-chart", width: W, height: H, viewBox: `0 0 ${W} ${H}` }, bars,
    b.length ? s("path", { class: "line-bridges", d: line }) : null,
    s("text", { x: 4, y: 14 }, `submissions (max ${top} per bucket)`),
    s("text", { x: W - 150, y: 14 }, `bridges (max ${btop})`),
    b.length ? [s("text", { x: pad, y: H - 10 }, when(b[0].start)), s("text", { x: W - pad - 120, y: H - 10 }, when(b[b.length - 1].start))] : null);
}

// ---- export, import, merge ----------------------------------------------------------------

async function transferTab(body, info) {
  if (!isAdmin()) return needsAdmin(body);
  const others = (await all("/v1/libraries")).filter((l) => l.name !== info.name);
  const result = h("div", { id: "transfer-result" });
  const file = h("input", { type: "file", id: "import-file", accept: ".safetensors,application/octet-stream" });
  const force = h("input", { type: "checkbox", id: "import-force" });
  const sources = h("select", { id: "merge-sources", multiple: true, size: Math.min(6, Math.max(others.length, 2)) },
    others.map((l) => h("option", { value: l.name }, `${l.name} (${l.size} assets)`)));
  const report = (what, r) => mount(result, h("p", { class: "card", id: "transfer-done" },
    `${what}: ${r.added} added, ${r.merged} merged; the library is now at version ${r.library_version}.`));
  const exportFile = async () => {
    const response = await call("GET", `${lib(info.name)}/export`, { raw: true });
    download(await response.blob(), `${info.name}.safetensors`);
    mount(result, h("p", { class: "card", id: "export-done" }, `Downloaded ${info.name}.safetensors (version ${info.version}).`));
  };
  const importFile = async () => {
    if (!file.files.length) return banner("Choose a library file first.");
    const r = await call("POST", `${lib(info.name)}/import`, { body: file.files[0], params: { force: force.checked ? "true" : undefined },
      headers: { "Content-Type": "application/octet-stream", "Idempotency-Key": crypto.randomUUID() } });
    report(`Imported ${file.files[0].name}`, r);
  };
  const merge = async () => {
    const picked = [...sources.selectedOptions].map((o) => o.value);
    if (!picked.length) return banner("Pick one or more source libraries.");
    const r = await call("POST", `${lib(info.name)}/merge`, { json: { sources: picked }, headers: { "Idempotency-Key": crypto.randomUUID() } });
    report(`Merged ${picked.join(", ")}`, r);
  };
  const guard = (fn) => () => fn().catch((e) => banner(e.message));
  mount(body,
    h("div", { class: "card" }, h("h2", {}, "Export"), h("p", { class: "muted" }, "The library as one safetensors file (assets, statistics, provenance, checksum)."),
      h("button", { id: "export", onclick: guard(exportFile) }, "Download")),
    h("div", { class: "card" }, h("h2", {}, "Import"), h("p", { class: "muted" }, "Absorb a library file under this library's budget; a file already imported here is refused unless forced."),
      h("div", { class: "row" }, file, h("label", {}, force, " import again (its assets count twice)"), h("button", { id: "import", onclick: guard(importFile) }, "Import"))),
    h("div", { class: "card" }, h("h2", {}, "Merge"), h("p", { class: "muted" }, "Absorb other libraries of this server (heaviest assets first)."),
      h("div", { class: "row" }, sources, h("button", { id: "merge", onclick: guard(merge) }, "Merge"))),
    result);
}

// ---- snapshots ---------------------------------------------------------------------------

async function snapshotsTab(body, info, params, base) {
  if (!isAdmin()) return needsAdmin(body);
  const snapshots = await get(`${lib(info.name)}/snapshots`);
  const again = () => go(`${base}/snapshots`, { t: Date.now() });
  const restore = (snap) => async () => {
    await call("POST", `${lib(info.name)}/snapshots/${encodeURIComponent(snap.id)}/restore`);
    banner(`Restored snapshot ${snap.id} (version ${snap.version}); what it replaced is kept as a new snapshot.`, true);
    again();
  };
  mount(body, h("div", { class: "row" }, h("button", { id: "snapshot-now", onclick: async () => {
    try { await call("POST", `${lib(info.name)}/snapshots`); again(); } catch (e) { banner(e.message); }
  } }, "Take a snapshot")),
  snapshots.length ? table([
    { label: "id", value: (x) => h("code", {}, x.id) }, { label: "taken", value: (x) => when(x.created_at) },
    { label: "reason", value: (x) => x.reason }, { label: "version", num: true, value: (x) => x.version },
    { label: "size", num: true, value: (x) => x.size }, { label: "by", value: (x) => x.actor },
    { label: "", value: (x) => h("button", { class: "plain", onclick: () => restore(x)().catch((e) => banner(e.message)) }, "Restore") },
  ], snapshots, { id: "snapshots" }) : h("p", { class: "muted", id: "snapshots" }, "No snapshots yet."));
}

// ---- keys --------------------------------------------------------------------------------

async function keysPage() {
  if (!isAdmin()) return needsAdmin(main());
  const keys = await get("/v1/keys");
  const secret = h("div", { id: "new-key" });
  const role = h("select", { id: "key-role" }, h("option", { value: "agent" }, "agent"), h("option", { value: "admin" }, "admin"));
  const scope = h("input", { type: "text", id: "key-scope", placeholder: "libraries, comma-separated (empty: all)" });
  const create = async (event) => {
    event.preventDefault();
    const libraries = scope.value.split(",").map((x) => x.trim()).filter(Boolean);
    const made = await call("POST", "/v1/keys", { json: { role: role.value, libraries: libraries.length ? libraries : null } });
    await keysPage();
    mount(document.getElementById("new-key"), h("div", { class: "card" }, h("p", {}, `New ${made.role} key ${made.id}. Copy the secret now: it is not shown again.`),
      h("p", { class: "secret", id: "secret" }, made.key)));
  };
  const revoke = (key) => async () => {
    await call("DELETE", `/v1/keys/${encodeURIComponent(key.id)}`);
    await keysPage();
    banner(`Revoked key ${key.id}.`, true);
  };
  mount(main(), h("h1", {}, "Keys"),
    h("form", { class: "card row", id: "create-key", onsubmit: (e) => create(e).catch((x) => banner(x.message)) },
      h("label", { for: "key-role" }, "role"), role, h("label", { for: "key-scope" }, "scope"), scope, h("button", { type: "submit" }, "Create key")),
    secret,
    table([
      { label: "id", value: (k) => h("code", {}, k.id) }, { label: "role", value: (k) => k.role },
      { label: "libraries", value: (k) => (k.libraries ? k.libraries.join(", ") : "all") },
      { label: "created", value: (k) => when(k.created_at) },
      { label: "", value: (k) => (k.id === me.id ? h("span", { class: "muted" }, "this key") : h("button", { class: "danger", onclick: () => revoke(k)().catch((e) => banner(e.message)) }, "Revoke")) },
    ], keys, { id: "keys" }));
}

window.addEventListener("hashchange", render);
render();
