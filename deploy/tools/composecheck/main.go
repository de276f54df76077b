// composecheck loads a compose file with compose-go, the loader that `docker compose config` uses, so CI can
// check the compose file's configuration (schema, interpolation, references between services, volumes and
// networks, depends_on conditions) on machines where no Docker engine or compose plugin is installed.
//
//	go run ./composecheck [-profile NAME]... [-print] FILE
//
// Every profile is enabled by default, so services behind a profile (the GPU worker) are checked too.
package main

import (
	"context"
	"flag"
	"fmt"
	"os"
	"path/filepath"
	"sort"
	"strings"

	"github.com/compose-spec/compose-go/v2/cli"
)

type listFlag []string

func (l *listFlag) String() string     { return strings.Join(*l, ",") }
func (l *listFlag) Set(v string) error { *l = append(*l, v); return nil }

func main() {
	var profiles listFlag
	flag.Var(&profiles, "profile", "profile to enable (repeatable; default: every profile, as --profile '*')")
	printModel := flag.Bool("print", false, "print the resolved model as YAML, as `docker compose config` does")
	flag.Parse()
	if flag.NArg() != 1 {
		fmt.Fprintln(os.Stderr, "usage: composecheck [-profile NAME]... [-print] COMPOSE_FILE")
		os.Exit(2)
	}
	if len(profiles) == 0 {
		profiles = listFlag{"*"}
	}
	file, err := filepath.Abs(flag.Arg(0))
	if err != nil {
		fail(err)
	}
	// The process environment is not passed in: the file must be valid with its own defaults, as CI sees it.
	opts, err := cli.NewProjectOptions([]string{file},
		cli.WithWorkingDirectory(filepath.Dir(file)),
		cli.WithDotEnv,
		cli.WithProfiles(profiles),
		cli.WithConsistency(true),
		cli.WithResolvedPaths(true),
	)
	if err != nil {
		fail(err)
	}
	project, err := opts.LoadProject(context.Background())
	if err != nil {
		fail(err)
	}
	if err := project.CheckContainerNameUnicity(); err != nil {
		fail(err)
	}
	if *printModel {
		out, err := project.MarshalYAML()
		if err != nil {
			fail(err)
		}
		os.Stdout.Write(out)
		return
	}
	names := project.ServiceNames()
	sort.Strings(names)
	fmt.Printf("compose-go: project %q is valid: %d services (%s), %d volumes, %d networks\n",
		project.Name, len(names), strings.Join(names, ", "), len(project.Volumes), len(project.Networks))
}

func fail(err error) {
	fmt.Fprintf(os.Stderr, "compose-go: %v\n", err)
	os.Exit(1)
}
