// The page's gRPC-Web client of ScoutService (generated from proto/ by protoc-gen-es), on the
// origin that served the page, with the bearer token when one is set.

import { createClient, type Client, type Interceptor } from "@connectrpc/connect";
import { createGrpcWebTransport } from "@connectrpc/connect-web";
import { ScoutService } from "./gen/scout/v1/scout_pb";

const TOKEN_KEY = "scout.token";

export function savedToken(): string {
  return localStorage.getItem(TOKEN_KEY) ?? "";
}

export function saveToken(token: string): void {
  if (token) {
    localStorage.setItem(TOKEN_KEY, token);
  } else {
    localStorage.removeItem(TOKEN_KEY);
  }
}

export type Scout = Client<typeof ScoutService>;

/** A client on `baseUrl` that sends the token `token()` returns (when not empty). */
export function scoutClient(baseUrl: string, token: () => string): Scout {
  const auth: Interceptor = (next) => (request) => {
    const value = token();
    if (value) {
      request.header.set("authorization", `Bearer ${value}`);
    }
    return next(request);
  };
  return createClient(ScoutService, createGrpcWebTransport({ baseUrl, interceptors: [auth] }));
}
