// contextcheck lists the files a `docker build` of ROOT would send as its build context, applying ROOT's
// .dockerignore with moby/patternmatcher (the matcher the Docker CLI and BuildKit use), so CI can check without
// a Docker engine that the images get every file the install needs and none of the local build outputs.
//
//	go run ./contextcheck ROOT      prints one path per line (slash-separated, relative to ROOT), sorted
package main

import (
	"fmt"
	"io/fs"
	"os"
	"path/filepath"
	"sort"
	"strings"

	"github.com/moby/patternmatcher"
	"github.com/moby/patternmatcher/ignorefile"
)

func main() {
	if len(os.Args) != 2 {
		fmt.Fprintln(os.Stderr, "usage: contextcheck ROOT")
		os.Exit(2)
	}
	root := os.Args[1]
	var patterns []string
	if f, err := os.Open(filepath.Join(root, ".dockerignore")); err == nil {
		patterns, err = ignorefile.ReadAll(f)
		f.Close()
		if err != nil {
			fail(err)
		}
	}
	pm, err := patternmatcher.New(patterns)
	if err != nil {
		fail(err)
	}
	var files []string
	err = filepath.WalkDir(root, func(path string, d fs.DirEntry, err error) error {
		if err != nil {
			return err
		}
		rel, err := filepath.Rel(root, path)
		if err != nil || rel == "." {
			return err
		}
		rel = filepath.ToSlash(rel)
		excluded, err := pm.MatchesOrParentMatches(rel)
		if err != nil {
			return err
		}
		if d.IsDir() {
			// An excluded folder is only walked when an exception pattern ("!...") could re-include something in
			// it, as the Docker CLI does; this keeps .venv and .git from being walked file by file.
			if excluded && !reincludable(pm, rel) {
				return filepath.SkipDir
			}
			return nil
		}
		if !excluded {
			files = append(files, rel)
		}
		return nil
	})
	if err != nil {
		fail(err)
	}
	sort.Strings(files)
	for _, f := range files {
		fmt.Println(f)
	}
}

func reincludable(pm *patternmatcher.PatternMatcher, dir string) bool {
	if !pm.Exclusions() {
		return false
	}
	for _, p := range pm.Patterns() {
		if !p.Exclusion() {
			continue
		}
		text := p.String()
		// A pattern starting with a wildcard may match anywhere; otherwise it must lie inside (or be) dir.
		if strings.HasPrefix(text, "*") || strings.HasPrefix(text, dir+"/") || text == dir ||
			strings.HasPrefix(dir+"/", strings.SplitN(text, "*", 2)[0]) {
			return true
		}
	}
	return false
}

func fail(err error) {
	fmt.Fprintf(os.Stderr, "contextcheck: %v\n", err)
	os.Exit(1)
}
