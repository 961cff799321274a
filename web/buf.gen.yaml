# Code for the page from ../proto, by the locally installed protoc-gen-es (npm run gen).
version: v2
plugins:
  - local: protoc-gen-es
    out: src/gen
    opt: target=ts
