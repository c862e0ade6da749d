// DOM helpers. Every string goes in as text (textContent, setAttribute on known attributes): the
// console never parses HTML, so an agent id or an event detail holding markup renders inert.
// Text nodes show Unicode's bidirectional formatting characters as escapes (\u202e): invisible, they
// would reorder a name as it is shown ("\u202e1-tobor" reads "robot-1"). The server refuses them in new
// names (schemas/library.py, whose BIDI_RANGES a test holds equal to these); older data may hold them.
const BIDI = /[\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]/g;

export const visible = (text) =>
  String(text).replace(BIDI, (c) => "\\u" + c.charCodeAt(0).toString(16).padStart(4, "0"));

// What a text field holds, with the escapes `visible` put there turned back into their characters: a
// filter pre-filled from the URL shows "\u202e" and still sends the character it stands for.
const ESCAPED = /\\u(061c|200e|200f|202[a-e]|206[6-9])/gi;
export const typed = (field) => field.value.replace(ESCAPED, (_, code) => String.fromCharCode(parseInt(code, 16)));

// Attributes whose value is not shown as text, kept exactly (a link's target, an element's id).
// Every other attribute (title, placeholder, alt, aria-label, a download's file name) is shown, and
// shows the bidirectional characters as escapes, as text nodes do. An <option>'s value is sent back
// to the server, so it stays as it came; its label is a text node.
const EXACT = new Set(["href", "id", "for", "name", "type", "autocomplete"]);

const SVG = "http://www.w3.org/2000/svg";

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  return fill(el, attrs, children);
}

export function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG, tag);
  return fill(el, attrs, children);
}

function fill(el, attrs, children) {
  for (const [name, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (name.startsWith("on")) el.addEventListener(name.slice(2), value);
    else if (name === "class") el.setAttribute("class", value);
    else if (name === "dataset") Object.assign(el.dataset, value);
    else if (name === "value") el.value = el.tagName === "OPTION" ? String(value) : visible(value);
    else if (name === "checked") el.checked = Boolean(value);
    else el.setAttribute(name, value === true ? "" : EXACT.has(name) ? String(value) : visible(value));
  }
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(visible(child)));
  }
  return el;
}

export function mount(root, ...children) {
  root.replaceChildren(...children.flat(Infinity).filter((c) => c !== null && c !== undefined && c !== false));
}

export const when = (iso) => (iso ? new Date(iso).toISOString().replace("T", " ").slice(0, 19) : "");
export const num = (x, digits = 3) => (Number.isInteger(x) ? String(x) : Number(x).toPrecision(digits));

export function banner(message, ok = false) {
  const el = document.getElementById("banner");
  if (!message) {
    el.hidden = true;
    return;
  }
  el.textContent = message;
  el.className = ok ? "ok" : "";
  el.hidden = false;
}

// A table: columns [{label, value(row), num?, sort?}], optional onclick(row).
export function table(columns, rows, { onclick, sortBy, onsort, id } = {}) {
  const head = h("tr", {}, columns.map((c) => {
    const arrow = sortBy && sortBy.key === c.sort ? (sortBy.dir === "asc" ? " ▲" : " ▼") : "";
    return h("th", { class: [c.num ? "num" : "", c.sort && onsort ? "sortable" : ""].join(" ").trim() || null,
      onclick: c.sort && onsort ? () => onsort(c.sort) : null }, c.label + arrow);
  }));
  const body = rows.map((row) => h("tr", { class: onclick ? "clickable" : null, onclick: onclick ? () => onclick(row) : null },
    columns.map((c) => h("td", { class: c.num ? "num" : null }, c.value(row)))));
  return h("table", { id }, h("thead", {}, head), h("tbody", {}, body));
}

// Colour for a value in [0, 1]: a blue-to-yellow ramp (viridis-like), as a CSS rgb().
export function ramp(t) {
  const stops = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const x = Math.min(Math.max(t, 0), 1) * (stops.length - 1);
  const i = Math.min(Math.floor(x), stops.length - 2);
  const f = x - i;
  const c = stops[i].map((v, j) => Math.round(v + f * (stops[i + 1][j] - v)));
  return `rgb(${c[0]}, ${c[1]}, ${c[2]})`;
}

export function download(blob, filename) {
  const url = URL.createObjectURL(blob);
  const a = h("a", { href: url, download: filename });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}
