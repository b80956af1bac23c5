// The study page's words that depend on a number (static/game/words.js).
// Run: node --test tests/js/

import assert from "node:assert/strict";
import { test } from "node:test";

import { duration, plural } from "../../static/game/words.js";

test("a count takes the noun that fits it", () => {
  assert.equal(plural(1, "try", "tries"), "1 try");
  assert.equal(plural(2, "try", "tries"), "2 tries");
  assert.equal(plural(0, "try", "tries"), "0 tries");
});

test("a wait is said in whole minutes and seconds, never as a fraction of a minute", () => {
  assert.equal(duration(300), "5 minutes");
  assert.equal(duration(60), "1 minute");
  assert.equal(duration(0.1 * 60), "6 seconds"); // idle_timeout_minutes = 0.1
  assert.equal(duration(1.5 * 60), "1 minute and 30 seconds");
  assert.equal(duration(2.25 * 60), "2 minutes and 15 seconds");
  assert.equal(duration(1), "1 second");
  assert.equal(duration(0.4), "0 seconds");
  assert.equal(duration(59.6), "1 minute"); // rounded to the second first
});
