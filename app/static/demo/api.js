// Talking to the service: JSON requests with a timeout, readable errors, retry delays.

export class ServiceError extends Error {
  // status: the HTTP status, or 0 when no answer came (network error, timeout)
  constructor(status, message, retryAfterS = null) {
    super(message);
    this.status = status;
    this.retryAfterS = retryAfterS;
  }
  get retryable() {
    // no answer, the service overloaded / restarting / timing out: the same request may pass
    return this.status === 0 || this.status === 429 || this.status >= 500;
  }
  get title() {
    return this.status ? `HTTP ${this.status}` : "No answer";
  }
}

// The service's JSON error as one line: {"detail": "..."} (404, 503, ...), FastAPI's 422 list
// {"detail": [{"loc": ["body", ...], "msg"}]}, or the Open Inference Protocol's {"error"}.
export function describeDetail(body) {
  if (body == null) return "";
  if (typeof body === "string") return body;
  const d = body.detail !== undefined ? body.detail : body.error;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) {
    return d.map((e) => {
      const loc = (e.loc || []).filter((p, i) => !(i === 0 && p === "body")).join(".");
      return loc ? `${loc}: ${e.msg}` : String(e.msg);
    }).join("; ");
  }
  return JSON.stringify(d === undefined ? body : d);
}

// fetch + JSON with a deadline; throws ServiceError on any failure.
export async function requestJSON(url, { method = "GET", body = null, timeoutMs = 15000 } = {}) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), timeoutMs);
  let resp;
  try {
    resp = await fetch(url, {
      method, signal: ctl.signal, cache: "no-store",
      headers: body == null ? {} : { "content-type": "application/json" },
      body: body == null ? null : JSON.stringify(body),
    });
  } catch (e) {
    clearTimeout(timer);
    const why = e.name === "AbortError" ? `no answer within ${timeoutMs / 1000} s`
      : "the service cannot be reached";
    throw new ServiceError(0, `${method} ${url}: ${why}`);
  }
  let text;
  try {
    text = await resp.text();
  } catch (e) {
    throw new ServiceError(0, `${method} ${url}: the answer was cut off (${e.message})`);
  } finally {
    clearTimeout(timer);
  }
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = null; }
  if (!resp.ok) {
    const ra = Number(resp.headers.get("retry-after"));
    const msg = describeDetail(data) || text.slice(0, 300) || resp.statusText;
    throw new ServiceError(resp.status, `${method} ${url}: ${msg}`,
      Number.isFinite(ra) && ra > 0 ? ra : null);
  }
  if (data === null) throw new ServiceError(resp.status, `${method} ${url}: not JSON`);
  return data;
}

// Delay before retry number `attempt` (0-based): 0.5 s doubling up to 8 s, at least the
// service's Retry-After.
export function retryDelayMs(attempt, retryAfterS = null) {
  const ms = Math.min(8000, 500 * 2 ** Math.min(attempt, 10));
  return Math.max(ms, (retryAfterS || 0) * 1000);
}

// An image, as a promise (rejects with a ServiceError).
export function loadImage(url, timeoutMs = 15000) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    const timer = setTimeout(() => {
      img.src = "";
      reject(new ServiceError(0, `GET ${url}: no answer within ${timeoutMs / 1000} s`));
    }, timeoutMs);
    img.onload = () => { clearTimeout(timer); resolve(img); };
    img.onerror = () => {
      clearTimeout(timer);
      reject(new ServiceError(0, `GET ${url}: the image could not be loaded`));
    };
    img.src = url;
  });
}
