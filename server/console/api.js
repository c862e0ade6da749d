// The console's one way to the server: relative URLs (works behind a path prefix), the key from
// sessionStorage as a Bearer header (no cookies, so no CSRF), errors as ApiError with the server's detail.

const KEY = "assetbridge.key";

export class ApiError extends Error {
  constructor(status, detail) {
    super(describe(status, detail));
    this.status = status;
    this.detail = detail;
  }
}

function describe(status, detail) {
  if (Array.isArray(detail)) {
    return `${status}: ` + detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
  }
  return `${status}: ${typeof detail === "string" ? detail : JSON.stringify(detail)}`;
}

export const session = {
  key: () => sessionStorage.getItem(KEY),
  set: (key) => sessionStorage.setItem(KEY, key),
  clear: () => sessionStorage.removeItem(KEY),
};

// The console is served at <prefix>/console/; the API lives at <prefix>/.
const ROOT = new URL("../", document.baseURI);

export async function call(method, path, { params, json, body, headers = {}, raw = false } = {}) {
  const url = new URL(path.replace(/^\//, ""), ROOT);
  for (const [name, value] of Object.entries(params || {})) {
    if (value === undefined || value === null || value === "") continue;
    for (const one of Array.isArray(value) ? value : [value]) url.searchParams.append(name, one);
  }
  const sent = { method, headers: { ...headers } };
  const key = session.key();
  if (key) sent.headers.Authorization = `Bearer ${key}`;
  if (json !== undefined) {
    sent.headers["Content-Type"] = "application/json";
    sent.body = JSON.stringify(json);
  } else if (body !== undefined) {
    sent.body = body;
  }
  const response = await fetch(url, sent);
  if (!response.ok) {
    let detail = response.statusText;
    try {
      detail = (await response.json()).detail;
    } catch (_) {
      /* not JSON */
    }
    throw new ApiError(response.status, detail);
  }
  if (raw) return response;
  if (response.status === 204) return null;
  return response.json();
}

export const get = (path, params) => call("GET", path, { params });

// Every item of a cursor-paginated list (pages of `limit`: the asset list takes 5,000 without tensors).
export async function all(path, params = {}, limit = 500) {
  const items = [];
  let cursor;
  do {
    const page = await get(path, { ...params, limit, cursor });
    items.push(...page.items);
    cursor = page.next_cursor;
  } while (cursor);
  return items;
}

export const lib = (name) => `/v1/libraries/${encodeURIComponent(name)}`;
