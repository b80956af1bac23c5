// The console's JSON client: GET and POST on /admin/api with the session cookie.
//
// A 401 means the session ended (signed out elsewhere, expired, account disabled): the
// page goes to the sign-in form, which brings the researcher back here afterwards.

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

function csrfToken() {
  return document.querySelector('meta[name="csrf-token"]')?.content ?? "";
}

/** A query string from an object, leaving out empty values. */
export function query(params) {
  const q = new URLSearchParams();
  for (const [k, v] of Object.entries(params ?? {})) {
    if (v !== undefined && v !== null && v !== "") q.set(k, String(v));
  }
  const s = q.toString();
  return s ? `?${s}` : "";
}

async function request(method, path, body) {
  const headers = { Accept: "application/json" };
  if (method !== "GET") {
    headers["X-CSRF-Token"] = csrfToken();
    headers["Content-Type"] = "application/json";
  }
  const res = await fetch(path, {
    method,
    headers,
    credentials: "same-origin",
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  if (res.status === 401) {
    const next = location.pathname + location.search;
    location.assign(`/admin/login?next=${encodeURIComponent(next)}`);
    throw new ApiError(401, "your session has ended: sign in again");
  }
  let data = null;
  try {
    data = await res.json();
  } catch {
    data = null;
  }
  if (!res.ok) {
    const detail = data && data.detail;
    const text =
      typeof detail === "string"
        ? detail
        : Array.isArray(detail)
          ? detail.map((d) => `${(d.loc || []).slice(1).join(".")}: ${d.msg}`).join("; ")
          : `${res.status} ${res.statusText}`;
    throw new ApiError(res.status, text);
  }
  return data;
}

export function getJSON(path, params) {
  return request("GET", path + query(params));
}

export function postJSON(path, body) {
  return request("POST", path, body ?? {});
}
